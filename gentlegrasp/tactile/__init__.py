"""TacTip sensing: the SSIM deformation and the sensor logic."""
