name: female_makehuman_sportsuit
description: average woman in A-pose wearing the CC0 MakeHuman sports suit (real garment asset, fitted by .mhclo)
seed: 7
subject: {phenotype: female, pose: a_pose, skin_tone: 0.4}
garments:
  - kind: makehuman
    path: assets/makehuman_cc0/female_sportsuit01/female_sportsuit01.mhclo
    layer: outer
