name: female_longsleeve_shorts
description: slim adult woman, A-pose, striped long-sleeve shirt over denim shorts
seed: 2
subject: {phenotype: female-slim, pose: a_pose, skin_tone: 0.12}
garments:
  - kind: shorts
    texture: {pattern: solid, color: "#4a6a9a"}
  - kind: longsleeve
    texture: {pattern: stripes, color: "#1f5f8b", color2: "#f4efe6", period: 0.035}
