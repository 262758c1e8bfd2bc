name: female_heavy_seated
description: heavy woman, seated-like bend, striped sweater over shorts
seed: 6
subject: {phenotype: female-heavy-short, pose: seated_bend, skin_tone: 0.95}
garments:
  - kind: shorts
    texture: {pattern: solid, color: "#7a2a4a"}
  - kind: sweater
    texture: {pattern: stripes, color: "#d8d0c0", color2: "#6a3a2a", period: 0.06}
