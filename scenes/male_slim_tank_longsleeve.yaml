name: male_slim_tank_longsleeve
description: slim tall man, a random plausible pose, tank top and trousers under a printed long-sleeve shirt
seed: 5
subject: {phenotype: male-slim-tall, pose: random-2, skin_tone: 0.45}
garments:
  - kind: tanktop
    texture: {pattern: solid, color: "#e8e8e8"}
  - kind: trousers
    texture: {pattern: solid, color: "#6b5b45"}
  - kind: longsleeve
    texture: {pattern: print, color: "#2d2d6b", color2: "#f0c030", text: "2DGS"}
