"""Kernel sources of smplgpu, installed as `smplgpu.kernels`: Warp kernel modules
(`warp_lbs`, `warp_fit`) and OpenCL C (`lbs.cl`, `fit.cl`)."""
