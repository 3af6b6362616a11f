"""EgoSteer shared contracts: geometry, the 48-D state layout, message schemas, codec and bus.

Everything that two services must agree on lives here and only here (DESIGN.md sections 2-3).
"""

__version__ = "0.1.0"
