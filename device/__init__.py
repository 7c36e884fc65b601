"""Everything that touches hardware, or pretends to (``device.sim``)."""
