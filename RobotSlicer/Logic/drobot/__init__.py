"""D-RobOT (paper Sec. 3.2): RobOT pre-alignment, a trained deformation network, RobOT post-processing.

- :mod:`.network` -- the multiscale point network and its deformation models (raw, spline on control points);
- :mod:`.data` -- training pairs generated online by the synthetic engine, with ground-truth displacements;
- :mod:`.training` -- the multiscale loss of Eq. ``training_loss``, the seeded, resumable training loop;
- :mod:`.weights` -- the shipped weights: SHA-256 and architecture checks;
- :mod:`.inference` -- a trained network as a :class:`~RobotSlicer.Logic.transforms.Transform` (raw, spline, LDDMM).
"""
