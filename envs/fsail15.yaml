# fsail15: the full FSAIL suite on ManiSkill3 Franka Panda tasks that run offline.
# Session 0: 10 base tasks x 100 demos. Sessions 1..5: one new task each, drawn 1 or 5 shots
# from a fixed pool of 10 demos. Each incremental task brings a new object, tool or action.
# Why these tasks and not others: docs/tasks.md.
name: fsail15
description: 10 base + 5 incremental Panda tasks (pick/push/pull/stack/peg/sphere/charger -> poke, roll, unstack, draw)
shots: [1, 5]
sim_backend: cpu
action_dim: 7                # pd_ee_delta_pose: 6 (panda_stick) or 7 (panda, with gripper)
defaults:
  obs_mode: state_dict
  control_mode: pd_ee_delta_pose
  num_demos: 100
  demo_seed: 0
  demo_seed_budget: 1000
  eval_seed: 1000000         # disjoint from every demo seed (checked at load)
  eval_episodes: 25
  eval_repeats: 5
tasks:
  # ---- session 0: base tasks ----
  - name: PickCube
    env_id: PickCube-v1
    split: base
    max_episode_steps: 150
    instruction: pick up the cube and move it to the goal position
    paraphrases:
      - grasp the cube and lift it to the target point
      - lift the block and carry it to the goal in the air
      - take the cube and bring it to the marked position
  - name: PushCube
    env_id: PushCube-v1
    split: base
    max_episode_steps: 150
    instruction: push the cube to the goal region
    paraphrases:
      - slide the cube onto the target
      - move the block forward to the marked goal
      - shove the cube until it reaches the goal area
  - name: PullCube
    env_id: PullCube-v1
    split: base
    max_episode_steps: 150
    instruction: pull the cube back to the goal region
    paraphrases:
      - drag the cube toward the robot onto the target
      - pull the block back to the marked goal
      - draw the cube in until it reaches the goal area
  - name: StackCube
    env_id: StackCube-v1
    split: base
    max_episode_steps: 250
    instruction: stack the red cube on top of the green cube
    paraphrases:
      - put the red block onto the green block
      - place the red cube on the green one
      - pile the red cube on top of the green cube
  - name: LiftPegUpright
    env_id: LiftPegUpright-v1
    split: base
    max_episode_steps: 300
    instruction: lift the peg and stand it upright
    paraphrases:
      - turn the lying peg so that it stands up
      - raise the peg into an upright position
      - set the peg on its end
  - name: PlaceSphere
    env_id: PlaceSphere-v1
    split: base
    max_episode_steps: 250
    instruction: place the sphere into the bin
    paraphrases:
      - put the ball in the container
      - drop the sphere inside the bin
      - move the ball into the box
  - name: PegInsertionSide
    env_id: PegInsertionSide-v1
    split: base
    max_episode_steps: 300
    instruction: insert the peg into the hole from the side
    paraphrases:
      - push the peg sideways into the box's hole
      - slide the peg into the side opening
      - fit the peg into the hole in the box
  - name: PlugCharger
    env_id: PlugCharger-v1
    split: base
    max_episode_steps: 300
    instruction: plug the charger into the wall socket
    paraphrases:
      - insert the charger plug into the receptacle
      - push the charger into the outlet
      - connect the charger to the socket
  - name: StackPyramid
    env_id: StackPyramid-v1
    split: base
    max_episode_steps: 400
    instruction: stack the three cubes into a pyramid
    paraphrases:
      - build a pyramid out of the three blocks
      - put one cube on top of the other two side by side
      - arrange the cubes as a small pyramid
  - name: PullCubeTool
    env_id: PullCubeTool-v1
    split: base
    max_episode_steps: 400
    instruction: use the hook tool to pull the cube closer
    paraphrases:
      - grab the tool and drag the cube toward the robot with it
      - pull the far cube in using the L-shaped tool
      - fetch the cube with the hook
  # ---- sessions 1..5: incremental tasks, in session order ----
  - name: PokeCube
    env_id: PokeCube-v1
    split: incremental
    num_demos: 10
    max_episode_steps: 250
    instruction: use the peg to poke the cube to the goal
    paraphrases:
      - grab the peg and push the cube onto the target with it
      - nudge the cube to the goal region with the peg
      - hold the peg and shove the cube to the marked goal
  - name: RollBall
    env_id: RollBall-v1
    split: incremental
    num_demos: 10
    max_episode_steps: 300
    instruction: roll the ball into the goal region
    paraphrases:
      - push the ball so that it rolls onto the target
      - strike the ball toward the goal area
      - send the ball rolling to the marked region
  - name: UnstackCube
    env_id: UnstackCube-v1
    split: incremental
    num_demos: 10
    max_episode_steps: 200
    instruction: take the red cube off the green cube and put it on the goal
    paraphrases:
      - unstack the red block and place it on the target
      - lift the top cube off and set it down at the goal
      - remove the red cube from the stack onto the marked spot
  - name: DrawTriangle
    env_id: DrawTriangle-v1
    split: incremental
    num_demos: 10
    max_episode_steps: 300     # the task holds 300 dots: it cannot step further
    instruction: draw the triangle on the table
    paraphrases:
      - trace the triangle outline with the stick
      - sketch the shown triangle on the tabletop
      - follow the triangle shape with the pen
  - name: DrawSVG
    env_id: DrawSVG-v1
    split: incremental
    num_demos: 10
    max_episode_steps: 500     # the task tracks 500 dots: it cannot step further
    instruction: draw the shape shown on the table
    paraphrases:
      - trace the outline of the figure with the stick
      - sketch the displayed drawing on the tabletop
      - follow the shape's strokes with the pen
