"""A synthetic driving-scene generator that writes true AV2 sensor logs.

    scene.py    terrain, road, ego and agent trajectories, static structures (city frame, metres, seconds)
    lidar.py    a spinning two-unit lidar ray-cast against the terrain and the oriented boxes
    writer.py   one log on disk in the AV2 sensor layout (sweeps, poses, annotations, map, calibration)
    config.py   the generator's settings
"""
