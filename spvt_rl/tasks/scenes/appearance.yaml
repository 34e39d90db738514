# The scenes' procedural textures and the materials that show them, one MuJoCo <texture> or
# <material> each, in the order they enter the model (spvt_rl.tasks.scenes.mjcf.Mjcf.appearance).
# texture: builtin (checker | flat), rgb1, rgb2, size (pixels), mark (edge | random) with markrgb
# and random (share of random marks), kind (2d | skybox); material: texture, rgba.

runway:
  textures:
    sky: {kind: skybox, builtin: flat, rgb1: [0.8, 0.85, 0.95], size: 8}
    concrete: {builtin: checker, rgb1: [0.62, 0.62, 0.6], rgb2: [0.58, 0.58, 0.56], mark: edge, markrgb: [0.45, 0.45, 0.45], size: 64}
    asphalt: {builtin: flat, rgb1: [0.25, 0.25, 0.26], mark: random, markrgb: [0.4, 0.4, 0.4], random: 0.15, size: 128}
    weathered: {builtin: checker, rgb1: [0.42, 0.42, 0.41], rgb2: [0.36, 0.36, 0.35], mark: random, markrgb: [0.2, 0.2, 0.2], random: 0.08, size: 128}
    grass1: {builtin: checker, rgb1: [0.25, 0.45, 0.18], rgb2: [0.3, 0.5, 0.2], mark: random, markrgb: [0.2, 0.35, 0.12], random: 0.3, size: 128}
    grass2: {builtin: flat, rgb1: [0.55, 0.5, 0.3], mark: random, markrgb: [0.4, 0.42, 0.2], random: 0.3, size: 128}
    grass3: {builtin: checker, rgb1: [0.15, 0.3, 0.12], rgb2: [0.2, 0.33, 0.14], mark: random, markrgb: [0.1, 0.2, 0.08], random: 0.3, size: 128}
  materials:
    runway_concrete: {texture: concrete}
    runway_asphalt: {texture: asphalt}
    runway_weathered: {texture: weathered}
    grass_fine: {texture: grass1}
    grass_dry: {texture: grass2}
    grass_dark: {texture: grass3}
    paint: {rgba: [0.95, 0.95, 0.95, 1]}
    shoulder: {texture: asphalt}
    rubber: {rgba: [0.05, 0.05, 0.05, 0.3]}
towns:
  textures:
    asphalt1: {builtin: flat, rgb1: [0.3, 0.3, 0.31], mark: random, markrgb: [0.42, 0.42, 0.42], random: 0.12, size: 128}
    asphalt2: {builtin: checker, rgb1: [0.36, 0.36, 0.35], rgb2: [0.33, 0.33, 0.33], mark: random, markrgb: [0.22, 0.22, 0.22], random: 0.1, size: 128}
    asphalt3: {builtin: checker, rgb1: [0.27, 0.27, 0.28], rgb2: [0.34, 0.34, 0.34], mark: edge, markrgb: [0.2, 0.2, 0.2], size: 64}
    ground: {builtin: checker, rgb1: [0.9, 0.9, 0.9], rgb2: [0.8, 0.8, 0.8], mark: random, markrgb: [0.6, 0.6, 0.6], random: 0.3, size: 128}
    paving: {builtin: checker, rgb1: [0.75, 0.74, 0.72], rgb2: [0.68, 0.67, 0.65], mark: edge, markrgb: [0.55, 0.55, 0.55], size: 32}
  materials:
    asphalt_fine: {texture: asphalt1}
    asphalt_worn: {texture: asphalt2}
    asphalt_patched: {texture: asphalt3}
    verge: {texture: ground}
    pavement: {texture: paving}
minicity:
  textures:
    floor: {builtin: checker, rgb1: [0.72, 0.72, 0.7], rgb2: [0.66, 0.66, 0.64], mark: edge, markrgb: [0.5, 0.5, 0.5], size: 64}
    foam: {builtin: checker, rgb1: [0.16, 0.17, 0.2], rgb2: [0.14, 0.15, 0.18], mark: random, markrgb: [0.22, 0.22, 0.25], random: 0.05, size: 128}
    vinyl: {builtin: flat, rgb1: [0.2, 0.2, 0.21], mark: random, markrgb: [0.26, 0.26, 0.27], random: 0.1, size: 128}
  materials:
    floor: {texture: floor}
    mat_foam: {texture: foam}
    mat_vinyl: {texture: vinyl}
neighbourhood:
  textures:
    lawn: {builtin: checker, rgb1: [0.3, 0.5, 0.2], rgb2: [0.27, 0.46, 0.18], mark: random, markrgb: [0.22, 0.38, 0.14], random: 0.25, size: 128}
    lawn_dry: {builtin: checker, rgb1: [0.5, 0.5, 0.28], rgb2: [0.45, 0.47, 0.25], mark: random, markrgb: [0.35, 0.4, 0.2], random: 0.25, size: 128}
    street: {builtin: flat, rgb1: [0.3, 0.3, 0.31], mark: random, markrgb: [0.4, 0.4, 0.4], random: 0.1, size: 128}
    bricks: {builtin: checker, rgb1: [0.62, 0.25, 0.18], rgb2: [0.55, 0.22, 0.16], mark: edge, markrgb: [0.75, 0.7, 0.65], size: 32}
  materials:
    lawn: {texture: lawn}
    lawn_dry: {texture: lawn_dry}
    street: {texture: street}
    bricks: {texture: bricks}
