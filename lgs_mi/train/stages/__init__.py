"""The decomposition's stages on one training core: ``whole`` (stage 1, one layer), ``inner`` (stage 2, the body
under the garment), ``outer`` (stage 3, the garment); ``base`` holds the protocol the trainer calls."""
