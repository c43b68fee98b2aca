# python recipes/frozen.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: frozen
  - _self_
