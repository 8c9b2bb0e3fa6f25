"""Neural network building blocks shared by every policy: the conditional 1-D U-Net, the
observation encoders (low-dimensional state, per-camera ResNet-18 with spatial-softmax keypoints) and the
int8 GEMM kernels of batch-1 CPU inference (``int8``). Imports torch and ``dfmp.train.errors`` only."""
