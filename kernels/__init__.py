"""Kernel sources of smplgpu, installed as `smplgpu.kernels`: Warp kernel modules
(`warp_lbs`) and OpenCL C (`lbs.cl`)."""
