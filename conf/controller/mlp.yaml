# Image MLP controller: Flatten -> [Linear (BatchNorm1d) ReLU]* -> Linear -> Tanh, output in [-1, 1]
kind: mlp
hidden: [128, 64, 32, 8]   # paper: path-following anchors (128, 64, 32, 8)
batchnorm: false           # true: like the authors' CARLA anchor (bounds use eval mode)
