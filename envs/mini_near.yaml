# mini_near: a small FSAIL suite whose incremental tasks are near neighbours of base tasks
# (pull ~ push, place a sphere ~ pick a cube), so that few-shot learning of a new task, and
# what CES adds to it, can be measured (mini's StackCube and LiftPegUpright are learned by no
# method from 1-5 demos: BENCHMARKS.md). Task definitions and demo settings are fsail15's,
# so its demo cache serves this suite too; the incremental pools are those tasks' 100 demos.
name: mini_near
description: 3 base tasks (push, pick, stack) and 2 incremental near neighbours (pull, place a sphere)
shots: [1, 5]
sim_backend: cpu
action_dim: 7
defaults:
  obs_mode: state_dict
  control_mode: pd_ee_delta_pose
  num_demos: 100
  demo_seed: 0
  demo_seed_budget: 1000
  eval_seed: 1000000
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
  - name: PickCube
    env_id: PickCube-v1
    split: base
    max_episode_steps: 150
    instruction: pick up the cube and move it to the goal position
    paraphrases:
      - grasp the cube and lift it to the target point
      - lift the block and carry it to the goal in the air
      - take the cube and bring it to the marked position
  - name: StackCube
    env_id: StackCube-v1
    split: base
    max_episode_steps: 250
    instruction: stack the red cube on top of the green cube
    paraphrases:
      - put the red block onto the green block
      - place the red cube on the green one
      - pile the red cube on top of the green cube
  # incremental sessions, in order
  - name: PullCube
    env_id: PullCube-v1
    split: incremental
    max_episode_steps: 150
    instruction: pull the cube back to the goal region
    paraphrases:
      - drag the cube toward the robot onto the target
      - pull the block back to the marked goal
      - draw the cube in until it reaches the goal area
  - name: PlaceSphere
    env_id: PlaceSphere-v1
    split: incremental
    max_episode_steps: 250
    instruction: place the sphere into the bin
    paraphrases:
      - put the ball in the container
      - drop the sphere inside the bin
      - move the ball into the box
