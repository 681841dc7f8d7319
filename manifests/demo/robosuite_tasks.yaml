# Task manifest of the robosuite demo (demo/robosuite): manual subtask descriptions (verbatim
# language-loss targets) and entities. Regenerate with focal_prep.demo.robosuite_demo.task_manifest().
tasks:
- task: stack the red cube on the green cube, then the blue cube on the red cube
  entities:
  - blue_cube
  - green_cube
  - red_cube
  success_when:                   # qc: relations on the last frame (sim-events rules on the recorded states)
  - on(red_cube, green_cube)
  - on(blue_cube, red_cube)
  subtasks:
  - description: pick up the red cube
    entities:
    - red_cube
  - description: place the red cube on the green cube
    entities:
    - red_cube
    - green_cube
  - description: pick up the blue cube
    entities:
    - blue_cube
  - description: place the blue cube on the red cube
    entities:
    - blue_cube
    - red_cube
- task: put the blue cube on the green cube
  entities:
  - blue_cube
  - green_cube
  success_when:
  - on(blue_cube, green_cube)
  subtasks:
  - description: pick up the blue cube
    entities:
    - blue_cube
  - description: place the blue cube on the green cube
    entities:
    - blue_cube
    - green_cube
