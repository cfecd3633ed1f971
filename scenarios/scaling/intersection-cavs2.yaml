# CAV scaling (benchmarks/bench_run.py, docs/benchmarks.md): the default intersection with 2
# connected vehicles instead of 4, everything else the same.
name: intersection-cavs2
seed: 5
frame_rate: 10
episode_seconds: 30
env:
  id: intersection-v1
  config:
    controlled_vehicles: 2
    initial_vehicle_count: 10
    spawn_probability: 0.6
cavs:
  count: 2
  choose: controlled
  ego: 0
cameras:
  width: 128
  height: 96
  fov_deg: 100
bev:
  cells: 128
  resolution: 0.5
# Buildings on the four corners, clear of the turning lanes (the inner corner of the lanes is
# about 11 m from the centre on each axis).
occluders:
  - {x: 30, y: 30, length: 30, width: 30, height: 12}
  - {x: -30, y: 30, length: 30, width: 30, height: 15}
  - {x: -30, y: -30, length: 30, width: 30, height: 10}
  - {x: 30, y: -30, length: 30, width: 30, height: 18}
appearance:
  lighting: [day, dusk, night]
  rain_probability: 0.2
comm:
  range_m: 70
  bandwidth_mbps: [0.1, 0.5, 1, 3, 6, 27, null]
  latency_ms: [0, 100]
  jitter_ms: 10
  loss: [0, 0.2]
fusion:
  strategies: [ego, mean, max, baf, attention, fcooper, attfuse]
