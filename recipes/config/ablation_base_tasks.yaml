# Number of base tasks (the first k of the suite's base session), TOPIC and finetune.
#   python recipes/ablation.py --config-name ablation_base_tasks suite=mini
defaults:
  - fsail
  - override method: topic
  - _self_
out_root: outputs/ablations/${suite}/base_tasks
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      base_tasks: 1,2,3
      method: finetune,topic
      shots: 1
  sweep:
    subdir: base_tasks=${base_tasks}/${method.name}/${shots}shot/seed${seed}
  callbacks:
    report:
      _target_: topic_rl.fsail.report.AblationReportCallback
      root: ${out_root}
      key: base_tasks
      title: "Number of base tasks, finetune and TOPIC"
