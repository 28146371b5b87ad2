"""The bake: a frame range to one shape key per frame, and its Alembic and USD export (``bake``).

Imports the core, ``io``, ``preview`` (a bake stops the preview) and ``bake`` only."""
