"""OpenCL: kernel sources, device selection, and programs built once per device and scene."""
