"""What `smplgpu synth` samples and how: the float64 specification (`sampling`), the
counter-based generator, the device samplers, and the procedural motion bank. The job itself is
`smplgpu.jobs.synth`, the reader of finished datasets `smplgpu.jobs.dataset`."""
