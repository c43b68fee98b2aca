# python recipes/joint.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: joint
  - _self_
