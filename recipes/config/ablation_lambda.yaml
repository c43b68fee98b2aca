# TOPIC's lambda1/lambda2 grid (paper Table 5), lambda2 = 1 - lambda1.
#   python recipes/ablation.py --config-name ablation_lambda suite=mini
defaults:
  - fsail
  - override method: topic
  - _self_
out_root: outputs/ablations/${suite}/lambda
method:
  options:
    lambda2: ${one_minus:${method.options.lambda1}}
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method.options.lambda1: 0.1,0.2,0.3,0.4,0.5
      shots: 1,5
  sweep:
    subdir: lambda1=${method.options.lambda1}/${shots}shot/seed${seed}
  callbacks:
    report:
      _target_: topic_rl.fsail.report.AblationReportCallback
      root: ${out_root}
      key: method.options.lambda1
      title: "TOPIC: lambda1 (lambda2 = 1 - lambda1), paper Table 5"
