name: minicity
