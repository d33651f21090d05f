"""Building blocks the networks share: ego compensation, the point/voxel encoder and the forward tail
(residual_flow.py), the sparse 3D U-Net (minkunet.py), the 4D U-Net of Flow4D (unet4d.py), the 2D U-Net
and the two-frame pillar model of FastFlow3D and DeFlow (unet2d.py, pillars.py), and point decoders."""
