kind: supervised
