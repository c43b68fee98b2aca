# python recipes/topic.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: topic
  - _self_
