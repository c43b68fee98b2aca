# Every method x shots x seed on a suite, then the comparison report (tables + plots).
#   python recipes/grid.py suite=mini                       # every method on mini (`make demo` uses --config-name demo)
#   python recipes/grid.py suite=fsail15 'seed=0,1,2' train.steps=8000 hydra/launcher=...   # any Hydra launcher
defaults:
  - fsail
  - _self_
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: finetune,replay,ewc,sprompts,lora,packnet,tsp,topic,joint
      shots: 1,5
      seed: "0"
  callbacks:
    report:
      _target_: topic_rl.fsail.report.GridReportCallback
      root: ${out_root}
