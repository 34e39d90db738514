name: carla_ref
