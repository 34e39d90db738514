# TorchRL TensorboardLogger: event files under <run dir>/tb (needs the tensorboard package)
backend: tensorboard
