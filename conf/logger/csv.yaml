# TorchRL CSVLogger: <run dir>/logs/<experiment>/scalars/<name>.csv
backend: csv
