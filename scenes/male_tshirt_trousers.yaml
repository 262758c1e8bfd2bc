name: male_tshirt_trousers
description: average adult man, walking step, printed t-shirt over trousers
seed: 1
subject: {phenotype: male, pose: walking, skin_tone: 0.3}
garments:
  - kind: trousers
    texture: {pattern: solid, color: "#28324a"}
  - kind: tshirt
    texture: {pattern: print, color: "#b02a2a", color2: "#ffffff", text: "LGS-MI"}
