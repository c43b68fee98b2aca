# TOPIC: task-specific prompts + the Continuous Evolution Strategy (CES) head merge.
name: topic
options:
  num_prompts: 5         # n (paper Fig. 5)
  projection: avg        # h: avg | linear | mlp (paper Table 6)
  stage2_steps: null     # BC steps per base task in stage 2 (null: session.steps)
  descriptor_samples: 512
  lambda1: 0.2           # task-specific share (paper Table 5)
  lambda2: 0.8           # W_base share
  relation: similarity   # s_ij: similarity | distance | softmax
  temperature: 0.1       # softmax relation only
  ces_normalize: false   # true: divide the merge by its coefficient sum (ours; the paper's is unnormalised)
  task_heads: false      # true: each seen task keeps the head of its own session (ours; the paper shares one)
  weight_scope: head     # W of a task: head | head+last_block | all (SPEC 3)
  lookup_margin: 0.0     # > 0: a task pick whose score beats the runner-up by less is counted ambiguous (results.json)
  own_templates: true    # key-pose templates seeded in an incremental session are its task's own: kept out of the merge, refit to it, hidden from earlier tasks (ours)
  refit_steps: 600       # own_templates: BC steps fitting the new task's prompts and own templates to the merged head (null: session.steps; 0: none); 600 measured above 150 and 1200 on mini (BENCHMARKS.md)
  refit_lr: 1.0e-3       # their lr
