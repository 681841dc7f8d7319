# Task manifest of the synthetic demo: the manual subtask descriptions (verbatim language-loss
# targets) and the entities of each subtask. Regenerate with focal_prep.demo.synthetic.task_manifest().
tasks:
- task: put the bowl on the plate and close the drawer
  entities:
  - bowl
  - drawer
  - plate
  subtasks:
  - description: pick up the bowl
    entities:
    - bowl
  - description: place the bowl on the plate
    entities:
    - bowl
    - plate
  - description: close the drawer
    entities:
    - drawer
- task: put the cube in the box
  entities:
  - box
  - cube
  subtasks:
  - description: pick up the cube
    entities:
    - cube
  - description: put the cube in the box
    entities:
    - cube
    - box
