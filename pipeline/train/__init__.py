"""Training the CCA detector and segmenter on simulated and real data (``carotid train``).

Needs the simulator (``device.sim``) to render training frames; it is imported lazily inside
``pipeline.train.simdata`` so that the rest of ``pipeline`` never depends on ``device``.
"""
