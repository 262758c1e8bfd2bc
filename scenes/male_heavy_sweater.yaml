name: male_heavy_sweater
description: heavy short man, canonical pose, dark skin, knit sweater over checked trousers
seed: 3
subject: {phenotype: male-heavy-short, pose: canonical, skin_tone: 0.8}
garments:
  - kind: trousers
    texture: {pattern: checks, color: "#5a4a3a", color2: "#3a2e24", period: 0.05}
  - kind: sweater
    texture: {pattern: knit, color: "#2f6b3a", color2: "#1d4424", period: 0.03}
    looseness: 0.03
