# Open Job Description job: the simulated training data of `make simdata` on a farm.
# Step "Simulate" has one task per chunk of sequences (each a Blender cloth simulation in the
# bpy module, writing <OutDir>/sequences/...; a rerun skips what exists); step "Pack" packs the
# chunks into the dataset layout (the same dataset as a one-machine `make simdata`).
#   openjd check farm/simdata.yaml
#   openjd run farm/simdata.yaml -p ProjectDir=$PWD -p OutDir=$PWD/data/simulated --run-dependencies --step Pack
specificationVersion: jobtemplate-2023-09
name: CAPE simulated training data
parameterDefinitions:
- name: ProjectDir
  type: PATH
  objectType: DIRECTORY
  dataFlow: IN
  description: The project checkout (holds capenet/ and models/).
- name: OutDir
  type: PATH
  objectType: DIRECTORY
  dataFlow: OUT
  description: The dataset folder (chunks go to OutDir/sequences).
- name: Python
  type: STRING
  default: python3
  description: A Python with the project's requirements (the bpy module among them); the project's is ProjectDir/.venv/bin/python.
- name: Chunks
  type: INT
  default: 8
  minValue: 1
  description: Tasks of the Simulate step (chunk k of Chunks takes every Chunks-th sequence).
- name: Sequences
  type: STRING
  default: train=216,val=8,test=16
  description: Sequences per phase (the defaults are make simdata's, capenet.data.simulated.DEFAULTS).
- name: Frames
  type: STRING
  default: train=40,val=40,test=60
  description: Motion frames per sequence, per phase.
- name: Replays
  type: STRING
  default: train=0,val=8,test=8
  description: Speed replays per phase (replay j plays sequence j's motion and garment at another speed).
- name: Repeats
  type: STRING
  default: train=0,val=0,test=16
  description: Repeats per phase (repeat j simulates sequence j again with the cloth 0.1 % heavier; make eval's noise floor).
- name: Seed
  type: INT
  default: 0
jobEnvironments:
- name: Project
  variables:
    PYTHONPATH: "{{Param.ProjectDir}}"
    ANNY_CACHE_DIR: "{{Param.ProjectDir}}/.cache/anny"
steps:
- name: Simulate
  parameterSpace:
    taskParameterDefinitions:
    - name: Chunk
      type: INT
      range: "1-{{Param.Chunks}}"
  script:
    actions:
      onRun:
        command: "{{Param.Python}}"
        args: ["-u", "-m", "capenet.data.simulated", "--out", "{{Param.OutDir}}", "--chunk", "{{Task.Param.Chunk}}/{{Param.Chunks}}",
               "--sequences", "{{Param.Sequences}}", "--frames", "{{Param.Frames}}", "--replays", "{{Param.Replays}}", "--repeats", "{{Param.Repeats}}", "--seed", "{{Param.Seed}}"]
- name: Pack
  dependencies:
  - dependsOn: Simulate
  script:
    actions:
      onRun:
        command: "{{Param.Python}}"
        args: ["-u", "-m", "capenet.data.simulated", "--out", "{{Param.OutDir}}", "--pack",
               "--sequences", "{{Param.Sequences}}", "--frames", "{{Param.Frames}}", "--replays", "{{Param.Replays}}", "--repeats", "{{Param.Repeats}}", "--seed", "{{Param.Seed}}"]
