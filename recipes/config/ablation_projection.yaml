# TOPIC's prompt projection h (paper Table 6).
#   python recipes/ablation.py --config-name ablation_projection suite=mini
defaults:
  - fsail
  - override method: topic
  - _self_
out_root: outputs/ablations/${suite}/projection
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method.options.projection: avg,linear,mlp
      shots: 1,5
  sweep:
    subdir: projection=${method.options.projection}/${shots}shot/seed${seed}
  callbacks:
    report:
      _target_: topic_rl.fsail.report.AblationReportCallback
      root: ${out_root}
      key: method.options.projection
      title: "TOPIC: prompt projection h, paper Table 6"
