# python recipes/packnet.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: packnet
  - _self_
