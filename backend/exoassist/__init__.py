"""exoassist: assistive NMPC force control of a series-elastic one-joint exoskeleton.

Layers point one way: ``model`` -> ``control`` -> ``sim`` -> ``service`` / ``cli``.
"""

__version__ = "0.1.0"
