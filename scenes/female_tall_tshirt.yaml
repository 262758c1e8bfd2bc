name: female_tall_tshirt
description: tall woman, arms raised, checked t-shirt over trousers
seed: 4
subject: {phenotype: female-tall, pose: arms_raised, skin_tone: 0.55}
garments:
  - kind: trousers
    texture: {pattern: solid, color: "#202020"}
  - kind: tshirt
    texture: {pattern: checks, color: "#e0c040", color2: "#303030", period: 0.04}
