# python recipes/lora.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: lora
  - _self_
