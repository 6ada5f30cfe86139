"""What `smplgpu synth` samples and how: the float64 specification (`sampling`), the
counter-based generator, the device samplers, the procedural motion bank and the reader
of finished datasets. The job itself is `smplgpu.jobs.synth`."""
