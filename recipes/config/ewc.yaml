# python recipes/ewc.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: ewc
  - _self_
