"""The bake: a frame range to one shape key per frame (``bake``), and its Alembic and USD files
(``export``).

Imports the core, ``io``, ``preview`` (a bake stops the preview) and ``bake`` only."""
