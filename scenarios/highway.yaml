# Four connected vehicles in dense four-lane highway traffic: cars in the neighbouring lanes
# hide each other. highway-env spreads its controlled vehicles hundreds of metres apart, so
# the CAVs are the first controlled vehicle and the three vehicles nearest to it.
name: highway
seed: 1
frame_rate: 10
episode_seconds: 40
env:
  id: highway-v0
  config:
    controlled_vehicles: 1
    lanes_count: 4
    vehicles_count: 30
    vehicles_density: 1.5
cavs:
  count: 4
  choose: nearest
cameras: {width: 128, height: 96, fov_deg: 100}
bev: {cells: 128, resolution: 0.5}
appearance:
  lighting: [day, dusk]
  rain_probability: 0.2
