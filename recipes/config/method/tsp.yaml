# TOPIC without CES (ablation): per-task prompts, found from the instruction; newest head acts.
name: tsp
options:
  num_prompts: 5         # n (paper Fig. 5)
  projection: avg        # h: avg | linear | mlp (paper Table 6)
  stage2_steps: null     # BC steps per base task in stage 2 (null: session.steps)
  descriptor_samples: 512
  task_heads: false      # true: each seen task keeps the head of its own session (ours; the paper shares one)
  weight_scope: head     # W of a task: head | head+last_block | all (SPEC 3)
  lookup_margin: 0.0     # > 0: a task pick whose score beats the runner-up by less is counted ambiguous (results.json)
  own_templates: true    # key-pose templates seeded in an incremental session are its task's own: later fine-tuning leaves them alone, earlier tasks never choose them (ours)
