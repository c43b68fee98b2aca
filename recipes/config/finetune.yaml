# python recipes/finetune.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: finetune
  - _self_
