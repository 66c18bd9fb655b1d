"""The application layer over the library: configuration, jobs, batches, the command line and the demo.

- :mod:`.config` -- presets and the job configuration (``config.json``), validated once.
- :mod:`.job` -- one registration job: read the inputs, extract particles if needed, register, write every output.
- :mod:`.batch` -- many jobs from a manifest, in processes or on a Dask cluster.
- :mod:`.cli` -- the ``robotslicer`` command (exit 2 on bad input, naming the flag; 1 on an internal error).
- :mod:`.demo` -- a synthetic CT pair generated and registered end to end.
"""
