# TOPIC's number of prompts n (paper Fig. 5).
#   python recipes/ablation.py --config-name ablation_prompts suite=mini
defaults:
  - fsail
  - override method: topic
  - _self_
out_root: outputs/ablations/${suite}/prompts
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method.options.num_prompts: 1,3,5,10
      shots: 1,5
  sweep:
    subdir: n=${method.options.num_prompts}/${shots}shot/seed${seed}
  callbacks:
    report:
      _target_: topic_rl.fsail.report.AblationReportCallback
      root: ${out_root}
      key: method.options.num_prompts
      title: "TOPIC: number of prompts n, paper Fig. 5"
