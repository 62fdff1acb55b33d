"""Endo-Depth training and export for edam: the standard Monodepth2 architecture (ResNet18
encoder, U-Net depth decoder) written independently, checkpoints in the Monodepth2 layout."""
