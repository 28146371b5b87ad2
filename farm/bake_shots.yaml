# Open Job Description job: bake a shot list (JSON or CSV, docs/farm.md) with scripts/bake_anim.py.
# Step "Bake" has one task per shot (Shot = 1..ShotCount): scripts/farm_shot.py reads the list,
# skips a shot whose outputs are up to date, else runs bake_anim.py under Blender
# (blender -b FILE -P scripts/bake_anim.py -- ...) or a Python with the bpy module; a failing shot
# fails its own task with bake_anim's one-line reason. ShotCount: `python scripts/farm_shot.py count LIST`.
#   openjd check farm/bake_shots.yaml
#   make farm-bake SHOTS=shots.json         (locally: one openjd session per shot, so a failing shot stops none of the others)
#   openjd run farm/bake_shots.yaml -p ProjectDir=$PWD -p ShotList=$PWD/shots.json -p ShotCount=3 -p Python=$PWD/.venv/bin/python
specificationVersion: jobtemplate-2023-09
name: CAPE bake shots
parameterDefinitions:
- name: ProjectDir
  type: PATH
  objectType: DIRECTORY
  dataFlow: IN
  description: The project checkout (holds scripts/farm_shot.py and scripts/bake_anim.py).
- name: ShotList
  type: PATH
  objectType: FILE
  dataFlow: IN
  description: The shot list, .json or .csv; its relative paths are relative to its folder.
- name: ShotCount
  type: INT
  minValue: 1
  description: Shots in the list, one task each (python scripts/farm_shot.py count LIST prints it).
- name: Python
  type: STRING
  default: python3
  description: A Python 3.9+ to run scripts/farm_shot.py (pure Python); the project's is ProjectDir/.venv/bin/python.
- name: Blender
  type: STRING
  default: .venv/bin/python
  description: >-
    The Blender command: a Blender executable (runs blender -b FILE -P bake_anim.py -- ...) or a Python
    with the bpy module (its name starts with python; runs python bake_anim.py --blend FILE ...).
    A relative path is taken in ProjectDir; the default is the project's Python with the bpy module.
- name: Force
  type: STRING
  default: "no"
  allowedValues: ["no", "yes"]
  description: yes bakes every shot again, also those whose outputs are up to date.
steps:
- name: Bake
  parameterSpace:
    taskParameterDefinitions:
    - name: Shot
      type: INT
      range: "1-{{Param.ShotCount}}"
  script:
    actions:
      onRun:
        command: "{{Param.Python}}"
        args: ["-u", "{{Param.ProjectDir}}/scripts/farm_shot.py", "bake", "{{Param.ShotList}}", "{{Task.Param.Shot}}",
               "--project", "{{Param.ProjectDir}}", "--blender", "{{Param.Blender}}", "--force", "{{Param.Force}}",
               "--path-mapping", "{{Session.PathMappingRulesFile}}"]
