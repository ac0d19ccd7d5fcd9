"""Job intake and validation, tiling, priorities, frame assembly, downsampling and output."""
