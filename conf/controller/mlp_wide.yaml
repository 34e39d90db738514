# The paper's PPO anchor for the drone: hidden (512, 512, 512, 100)
kind: mlp
hidden: [512, 512, 512, 100]
batchnorm: false
