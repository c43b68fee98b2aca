# Base session: train the multi-task policy on a suite's base tasks, then evaluate it.
#   python recipes/base.py suite=mini
#   python recipes/base.py suite=fsail15 train.steps=20000 hydra.run.dir=outputs/base/fsail15/s20000
suite: mini              # envs/<suite>.yaml
seed: 0
wordings: paraphrases     # training samples worded by: paraphrases (the suite's instruction and paraphrases) | instruction (as recipes/fsail.py)
threads: 1                # torch threads: 1 where jobs share the cores; a run alone may use every core
train_seed_episodes: 10   # also roll out from this many training-demo initial states (0: skip)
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
  keypose_toward_frames: false  # keypose: also frames at each object or goal facing another one (true: RollBall's strike from 5 demos, but mini's 1-shot grid lower; BENCHMARKS.md, the diagonal)
  keypose_min_move: [0.005, 0.05]  # keypose: pass over a first key pose this close (m, rad) to the current tcp pose with the gripper unchanged (null: never)
  positions: tcp         # tcp: the state tokenizer sees frame positions relative to the tcp (translation-invariant choices) | world
  joint_velocities: null   # read agent/qvel: null = not for keypose (each query sees a settled arm, demos pass their key frames moving: BENCHMARKS.md, the diagonal), yes for dense | true | false
  horizon: 16            # dense: H, actions predicted per query (measured against 4, 8, 32: BENCHMARKS.md)
  max_tokens: 16         # m: language tokens per instruction
  max_entry_dim: 32
  head: mlp              # mlp: deterministic chunk, L1 | diffusion: DDPM-trained, DDIM-sampled (train.loss_function unused)
  diffusion_steps: 100   # diffusion head: noise levels in training
  diffusion_sample_steps: 10   # diffusion head: DDIM steps per policy query
  obs_noise: 0.1         # std of training-time noise on normalised state values (measured: BENCHMARKS.md)
train:
  steps: 3000
  batch_size: 256
  lr: 1.0e-3            # measured better than 3e-4 for the base session on mini (BENCHMARKS.md)
  weight_decay: 1.0e-4
  warmup_steps: 100
  grad_clip: 1.0
  loss_function: l1
  action_norm: true      # fit per-dimension action mean/std on the base data; the loss counts in those units
  checkpoint_every: 500
eval:                    # with policy.action=keypose, steps_per_chunk and temporal_ensemble do not apply
  executor: null         # key poses: KeyPoseEnv's ExecutorConfig fields (null: its defaults, the closed loop on a held object with refine_held=3; {refine_held:0}: open loop)
  episodes: null         # null: the suite's eval_episodes
  repeats: null          # null: the suite's eval_repeats
  num_workers: 2
  steps_per_chunk: 4
  temporal_ensemble: true   # measured better than receding horizon on mini and fsail15 (BENCHMARKS.md)
  backend: serial        # measured faster than one process per env on 2 cores (BENCHMARKS.md)
  video_dir: null        # a folder: record the first episodes of each task as mp4
  video_episodes: 1
logger:
  backend: wandb         # wandb (offline unless WANDB_API_KEY is set) | csv | ""
  project: topic-rl
hydra:
  run:
    dir: outputs/base/${suite}/seed${seed}
  job:
    chdir: false
