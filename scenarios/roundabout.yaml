# A roundabout: highway-env creates one controlled vehicle here, so the other connected
# vehicles are the traffic (IDM-driven) nearest to it.
name: roundabout
seed: 2
frame_rate: 10
episode_seconds: 20
env:
  id: roundabout-v0
cavs:
  count: 3
  choose: nearest
cameras: {width: 128, height: 96, fov_deg: 100}
bev: {cells: 128, resolution: 0.5}
occluders:
  - {x: 0, y: 0, length: 12, width: 12, height: 4}   # the central island's monument
appearance:
  lighting: [day, night]
