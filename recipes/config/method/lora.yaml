# TAIL-style per-task LoRA adapters on the frozen base policy, chosen from the instruction (docs/fsail.md).
name: lora
options:
  rank: 8                # r of every adapter
  alpha: 16.0            # the update is alpha / r * B A
  targets: mvte+head     # linear layers with adapters: mvte+head | head | all
  dropout: 0.0           # on the adapters' input while training
  train_templates: true  # train the key-pose templates seeded for the task with its adapters
  lr: 3.0e-3             # the adapters' learning rate (null: session.lr); measured in BENCHMARKS.md ("lora and packnet")
  lookup_margin: 0.0     # > 0: a task pick whose score beats the runner-up by less is counted ambiguous (results.json)
