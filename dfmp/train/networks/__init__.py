"""Neural network building blocks shared by every policy: the conditional 1-D U-Net and the
observation encoders (low-dimensional state, per-camera ResNet-18 with spatial-softmax keypoints)."""
