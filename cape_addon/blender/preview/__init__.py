"""The live preview: one frame at a time, on frame changes and setting changes (``preview``),
decoded ahead of the playhead (``ahead``), kept across loads and saves (``handlers``).

Imports the core, ``io`` and ``preview`` only."""
