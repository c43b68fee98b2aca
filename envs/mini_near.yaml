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
    eval_paraphrases:
      - nudge the cube forward until it sits on the goal
      - move the cube ahead onto the target zone by pushing it
      - press the block forward into the goal area
      - push the block away from the robot onto the target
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
  - name: StackCube
    env_id: StackCube-v1
    split: base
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
    eval_paraphrases:
      - bring the cube back toward the robot onto the goal
      - tug the block backward to the target zone
      - "draw the cube toward the robot's base until it is on the goal"
      - pull the cube in to the marked area
  - name: PlaceSphere
    env_id: PlaceSphere-v1
    split: incremental
    max_episode_steps: 250
    instruction: place the sphere into the bin
    paraphrases:
      - put the ball in the container
      - drop the sphere inside the bin
      - move the ball into the box
    eval_paraphrases:
      - put the ball into the bin
      - drop the ball in the container
      - place the sphere inside the box
      - move the round ball into the little bin
