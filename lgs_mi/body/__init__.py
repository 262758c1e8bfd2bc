"""The body model: Anny (Apache-2.0 code, CC0 MakeHuman assets), offline, single-surface topology.

``BodyModel`` builds the model once per process (first use builds a cache under ``ANNY_CACHE_DIR``, default
``<repo>/.cache/anny``), ``phenotype`` / ``poses`` name adult phenotypes and poses, and ``BodyModel.instance``
returns the mesh, skinning weights, per-bone transforms rest → posed, body-part labels and COCO keypoints.
"""
from .model import BodyInstance, BodyModel, body_model
from .phenotype import PHENOTYPE_LABELS, phenotype_preset, random_adult
from .poses import POSES, pose_parameters

__all__ = ["BodyModel", "BodyInstance", "body_model", "PHENOTYPE_LABELS", "phenotype_preset", "random_adult",
           "POSES", "pose_parameters"]
