# Second tiny scene (tests, `lgs-mi demo --quick --tryon`): another body to try the tiny scene's t-shirt on.
name: tiny_female
description: slim adult woman, long-sleeve shirt over shorts, A-pose; 2 elevations x 4 azimuths at 64 px
seed: 3
subject:
  phenotype: female-slim
  pose: a_pose
  skin_tone: 0.15
garments:
  - kind: shorts
    texture: {pattern: solid, color: "#4a6a9a"}
  - kind: longsleeve
    texture: {pattern: stripes, color: "#1f5f8b", color2: "#f4efe6", period: 0.05}
render:
  resolution: 64
  elevations_deg: [0, 20]
  azimuths: 4
