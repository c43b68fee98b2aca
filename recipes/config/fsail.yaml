# One FSAIL run: a method through sessions 0..T of a suite, evaluated after every session.
#   python recipes/fsail.py method=replay suite=mini shots=1 seed=0
# The per-method recipes (recipes/finetune.py, replay.py, ...) are this with `method` set;
# recipes/grid.py runs methods x shots x seeds and writes the comparison report.
defaults:
  - method: finetune
  - _self_
suite: mini              # envs/<suite>.yaml, or a path
shots: 1                 # demos per incremental task
seed: 0                  # training seed: shots drawn, batches, initialisation
base_tasks: null         # keep only the first k base tasks (the base-task ablation); null: all
wordings: paraphrases    # what samples are worded with: paraphrases (each sample one of the suite's instruction and paraphrases; never eval_paraphrases) | instruction (BENCHMARKS.md, "Task lookup")
out_root: outputs/fsail/${suite}
base_threads: null       # torch threads while the base session trains (0: every core; null: 1, as the sessions): the jobs sharing it wait for it
progress: true           # progress bars (false: one log line per session; the demo's side-by-side jobs)
shot_seed_episodes: 0    # >0: after each incremental session, also roll out from the new tasks' own shot seeds (diagnostic)
policy:
  width: 128
  depth: 3
  heads: 4
  action: keypose        # keypose: the next key end-effector pose(s), reached by the executor (SPEC 2) | dense: H-step action chunks (the baseline)
  keyposes: 1            # K: key poses predicted per query (keypose; the executor reaches the first)
  keypose_prototypes: 128 # offset templates the key-pose head chooses among; a session seeds at most half the free ones (fsail15's base: 64 for its 64 key frames; with 64, LiftPegUpright 0.00 against 0.92: BENCHMARKS.md)
  keypose_anchors: held  # keypose: the head may move an object frame instead of the tcp: held (only an object the fingers hold) | holding (the held object whenever there is one: better trained alone, no gain in the fsail15 base: BENCHMARKS.md, "Anchoring the held object") | true (any object) | false
  keypose_templates: seeded  # keypose: the candidate templates: seeded (only those seeded from demos so far) | all
  keypose_held_frames: false  # keypose: the object in the fingers may be a reference frame (true) or not
  keypose_toward_frames: false  # keypose: also frames at each object or goal facing another one: true | sessions (the incremental sessions only; the base is the one without) | false (true: RollBall's strike from 5 demos, but mini's 1-shot grid lower; BENCHMARKS.md, the diagonal)
  keypose_min_move: [0.005, 0.05]  # keypose: pass over a first key pose this close (m, rad) to the current tcp pose with the gripper unchanged (null: never)
  positions: tcp         # tcp: the state tokenizer sees frame positions relative to the tcp (translation-invariant choices) | world
  joint_velocities: null   # read agent/qvel: null = not for keypose (each query sees a settled arm, demos pass their key frames moving: BENCHMARKS.md, the diagonal), yes for dense | true | false
  horizon: 16            # dense: H, actions predicted per query (measured against 4, 8, 32: BENCHMARKS.md)
  max_tokens: 16
  max_entry_dim: 32
  head: mlp              # mlp: deterministic chunk, L1 | diffusion: DDPM-trained, DDIM-sampled (train.loss_function unused)
  diffusion_steps: 100   # diffusion head: noise levels in training
  diffusion_sample_steps: 10   # diffusion head: DDIM steps per policy query
  obs_noise: 0.1         # std of training-time noise on normalised state values (measured: BENCHMARKS.md)
train:                   # the base session (shared by every method with the same settings)
  steps: 3000
  batch_size: 256
  lr: 1.0e-3            # measured better than 3e-4 for the base session on mini (BENCHMARKS.md)
  weight_decay: 1.0e-4
  warmup_steps: 100
  grad_clip: 1.0
  loss_function: l1
  action_norm: true      # fit per-dimension action mean/std on the base data; the loss counts in those units
  checkpoint_every: 500
session:                 # every incremental session
  steps: 300
  batch_size: 64
  lr: 3.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 20
  grad_clip: 1.0
  loss_function: l1
  object_shift: 0.15     # key poses: objects moved apart at random in training (m, BENCHMARKS.md, the diagonal; 0: off)
  gripper_weight: 4.0    # key poses: a wrong gripper's cost in pose-error units (cm); 1 let TOPIC's refit grasp UnstackCube with an open-gripper template, 0/5 against 5/5 (BENCHMARKS.md)
  checkpoint_every: 100000
eval:                    # with policy.action=keypose, steps_per_chunk and temporal_ensemble do not apply
  executor: null         # key poses: KeyPoseEnv's ExecutorConfig fields (null: its defaults, the closed loop on a held object with refine_held=3; {refine_held:0}: open loop)
  episodes: null         # null: the suite's eval_episodes
  repeats: null          # null: the suite's eval_repeats
  num_workers: 2
  steps_per_chunk: 4
  temporal_ensemble: true
  backend: serial        # measured faster than one process per env on 2 cores (BENCHMARKS.md)
  video_dir: null        # a folder: record the first episodes of each task as mp4
  video_episodes: 1
  instructions: train     # train | paraphrase: each episode worded by one of the task's held-out eval_paraphrases (the lookup is not told)
logger:
  backend: wandb         # wandb (offline unless WANDB_API_KEY is set) | csv | ""
  project: topic-rl
hydra:
  run:
    dir: ${out_root}/${method.name}/${shots}shot/seed${seed}
  sweep:
    dir: ${out_root}
    subdir: ${method.name}/${shots}shot/seed${seed}
  job:
    chdir: false
