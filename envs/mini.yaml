# mini: the smallest FSAIL suite (3 base + 2 incremental of the fastest planner tasks).
# `make demo` and the tests run on it; same code path as fsail15, fewer demos.
name: mini
description: 3 base tasks (push, pull, pick) and 2 incremental tasks (stack, lift a peg upright)
shots: [1, 5]
sim_backend: cpu
action_dim: 7            # pd_ee_delta_pose with the gripper: every mini task is a Panda arm
defaults:
  obs_mode: state_dict
  control_mode: pd_ee_delta_pose
  num_demos: 100           # base: demos per task (30 measured far worse: BENCHMARKS.md)
  demo_seed: 0
  demo_seed_budget: 300    # planner seeds 0..299 may be tried
  eval_seed: 1000000       # evaluation seeds start here: disjoint from every demo seed
  eval_episodes: 10
  eval_repeats: 3
tasks:
  - name: PushCube
    env_id: PushCube-v1
    split: base
    max_episode_steps: 150
    instruction: push the cube to the goal region
    paraphrases:
      - slide the cube onto the target
      - move the block forward to the marked goal
      - shove the cube until it reaches the goal area
    eval_paraphrases:
      - nudge the cube forward until it sits on the goal
      - move the cube ahead onto the target zone by pushing it
      - press the block forward into the goal area
      - push the block away from the robot onto the target
  - name: PullCube
    env_id: PullCube-v1
    split: base
    max_episode_steps: 150
    instruction: pull the cube back to the goal region
    paraphrases:
      - drag the cube toward the robot onto the target
      - pull the block back to the marked goal
      - draw the cube in until it reaches the goal area
    eval_paraphrases:
      - bring the cube back toward the robot onto the goal
      - tug the block backward to the target zone
      - "draw the cube toward the robot's base until it is on the goal"
      - pull the cube in to the marked area
  - name: PickCube
    env_id: PickCube-v1
    split: base
    max_episode_steps: 150
    instruction: pick up the cube and move it to the goal position
    paraphrases:
      - grasp the cube and lift it to the target point
      - lift the block and carry it to the goal in the air
      - take the cube and bring it to the marked position
    eval_paraphrases:
      - raise the cube off the table and hold it at the goal
      - lift the block up to the target location
      - grab the cube and bring it up to the point in the air
      - carry the cube up to where the goal marker floats
  # incremental sessions, in order: each brings a new object or action
  - name: StackCube
    env_id: StackCube-v1
    split: incremental
    num_demos: 5             # the fixed pool the 1- and 5-shot sessions draw from
    max_episode_steps: 250
    instruction: stack the red cube on top of the green cube
    paraphrases:
      - put the red block onto the green block
      - place the red cube on the green one
      - pile the red cube on top of the green cube
    eval_paraphrases:
      - set the red cube down on the green cube
      - place the red block on top of the green one
      - put the red cube onto the green cube to make a stack
      - build a two-cube tower with red on green
  - name: LiftPegUpright
    env_id: LiftPegUpright-v1
    split: incremental
    num_demos: 5
    max_episode_steps: 300
    instruction: lift the peg and stand it upright
    paraphrases:
      - turn the lying peg so that it stands up
      - raise the peg into an upright position
      - set the peg on its end
    eval_paraphrases:
      - stand the peg up on its end
      - rotate the lying peg until it is vertical
      - make the peg stand upright on the table
      - tip the flat peg up so that it points to the ceiling
