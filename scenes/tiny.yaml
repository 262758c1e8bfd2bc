# Tiny scene for tests: few views, low resolution.
name: tiny
description: adult male, t-shirt over shorts, canonical pose; 2 elevations x 4 azimuths at 64 px
seed: 0
subject:
  phenotype: male
  pose: canonical
  skin_tone: 0.35
garments:
  - kind: shorts
    texture: {pattern: solid, color: "#30405a"}
  - kind: tshirt
    texture: {pattern: stripes, color: "#c03028", color2: "#f2f2f2", period: 0.05}
render:
  resolution: 64
  elevations_deg: [0, 20]
  azimuths: 4
