"""What the user sees and clicks: operators, the panels, the settings on each object and the
add-on preferences. Gathers settings and calls one function of ``preview``, ``bake`` or ``io``."""
