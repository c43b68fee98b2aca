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
    eval_paraphrases:
      - raise the cube off the table and hold it at the goal
      - lift the block up to the target location
      - grab the cube and bring it up to the point in the air
      - carry the cube up to where the goal marker floats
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
  - name: LiftPegUpright
    env_id: LiftPegUpright-v1
    split: base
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
  - name: PlaceSphere
    env_id: PlaceSphere-v1
    split: base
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
  - name: PegInsertionSide
    env_id: PegInsertionSideGoal-v1
    split: base
    max_episode_steps: 300
    instruction: insert the peg into the hole from the side
    paraphrases:
      - push the peg sideways into the box's hole
      - slide the peg into the side opening
      - fit the peg into the hole in the box
    eval_paraphrases:
      - push the peg into the side hole of the box
      - slide the peg horizontally into the opening
      - insert the peg into the box from its side
      - fit the peg sideways into the hole
  - name: PlugCharger
    env_id: PlugCharger-v1
    split: base
    max_episode_steps: 300
    executor: {motion: screw, refine_aim: tcp}  # 0.5 mm of clearance: the demos' own key poses replay
                               # 10/20 with mplib's screw motions and re-aims from the tcp, 4/20 by
                               # straight lines (BENCHMARKS.md, "The executor replaying")
    instruction: plug the charger into the wall socket
    paraphrases:
      - insert the charger plug into the receptacle
      - push the charger into the outlet
      - connect the charger to the socket
    eval_paraphrases:
      - plug the charger into the socket on the wall
      - "push the charger's prongs into the outlet"
      - insert the charger into the wall receptacle
      - connect the plug to the wall outlet
  - name: StackPyramid
    env_id: StackPyramid-v1
    split: base
    max_episode_steps: 400
    keyframes: path_error      # the first cube is pushed along a turning path with closed fingers: PerAct's
                               # stops replay 1/20, waypoints within 5 mm of the path 5/10 (BENCHMARKS.md)
    executor: {motion: screw}  # the push turns the hand as mplib's screw motions do: the demos' own key poses
                               # replay 16/20 (closed loop 14/20), by straight lines 11/20 (BENCHMARKS.md)
    instruction: stack the three cubes into a pyramid
    paraphrases:
      - build a pyramid out of the three blocks
      - put one cube on top of the other two side by side
      - arrange the cubes as a small pyramid
    eval_paraphrases:
      - make a pyramid from the three cubes
      - place two cubes side by side and the third on top of them
      - build a three-block pyramid
      - arrange three cubes so that one rests on the other two
  - name: PullCubeTool
    env_id: PullCubeTool-v1
    split: base
    max_episode_steps: 400
    instruction: use the hook tool to pull the cube closer
    paraphrases:
      - grab the tool and drag the cube toward the robot with it
      - pull the far cube in using the L-shaped tool
      - fetch the cube with the hook
    eval_paraphrases:
      - pick up the hook and drag the cube toward you with it
      - use the L-shaped stick to bring the cube in
      - grab the tool and pull the distant cube closer
      - reach the cube with the hook and pull it back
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
    eval_paraphrases:
      - push the cube to the goal using the peg
      - hold the peg and use it to move the cube onto the target
      - poke the cube with the peg until it reaches the goal
      - pick up the peg and nudge the cube to the marked region with it
  - name: RollBall
    env_id: RollBall-v1
    split: incremental
    num_demos: 10
    max_episode_steps: 300
    executor:                  # a strike: at 1 cm per control step the ball stops short of the goal
      max_step_m: 0.02         # (replays 0/10; 2 cm: 10/10, BENCHMARKS.md "The executor replaying")
    instruction: roll the ball into the goal region
    paraphrases:
      - push the ball so that it rolls onto the target
      - strike the ball toward the goal area
      - send the ball rolling to the marked region
    eval_paraphrases:
      - roll the ball onto the goal
      - push the ball so it rolls into the target area
      - give the ball a push to roll it to the goal region
      - send the ball rolling toward the marked area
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
    eval_paraphrases:
      - lift the red cube off the green one and place it on the goal
      - take the top cube from the stack and put it on the target
      - remove the red block from the green block and set it at the goal
      - unstack the cubes by moving the red one to the goal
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
    eval_paraphrases:
      - draw a triangle on the table
      - sketch a triangle with the pen
      - trace the triangle on the tabletop
      - use the stick to draw the three-sided shape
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
    eval_paraphrases:
      - draw the displayed figure on the table
      - trace the shown shape with the pen
      - copy the outline on the table with the stick
      - "follow the figure's lines with the pen on the tabletop"
