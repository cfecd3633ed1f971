# A highway on-ramp merge: one controlled vehicle in highway-env; the connected vehicles are
# it and the traffic nearest to it.
name: merge
seed: 3
frame_rate: 10
episode_seconds: 20
env:
  id: merge-v0
cavs:
  count: 3
  choose: nearest
cameras: {width: 128, height: 96, fov_deg: 100}
bev: {cells: 128, resolution: 0.5}
appearance:
  lighting: [day, dusk]
  rain_probability: 0.3
