name: female_tall_tshirt_only
description: tall woman, walking step, a checked t-shirt and nothing under it (a body for trying skin-tight garments on)
seed: 8
subject: {phenotype: female-tall, pose: walking, skin_tone: 0.6}
garments:
  - kind: tshirt
    texture: {pattern: checks, color: "#3a7a5a", color2: "#e8e0d0", period: 0.045}
