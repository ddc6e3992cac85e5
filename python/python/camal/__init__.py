"""camal: visual place recognition (CAMAL) on robot drive logs, from Python.

The library's stages, as the `camal` CLI runs them (same numerics, bit-identical
descriptors):

    import camal
    pipeline = camal.Pipeline.load("pipelines/sample.toml")
    encoder = pipeline.encoder()                 # codebook trained or loaded as the CLI does
    descriptors = encoder.encode(images)         # uint8 (N, H, W, 3) -> float32 (N, D)
    db = camal.Database.open("camal-out/sample/reference.camaldb")
    indices, scores = db.search(descriptors, k=5)

`decode_image` turns an MCAP image message's bytes into pixels (`decode_image_file` an
image file's); `Pipeline.write_map` and `Pipeline.match_encoded` are `camal index` and
`camal match` on frames encoded here; `evaluate` computes the
metrics on any score source. Errors are `camal.CamalError`, with the CLI's messages.
"""

from ._camal import (
    IMAGE_EXTENSIONS,
    IMAGE_SCHEMAS,
    CamalError,
    Database,
    Encoder,
    Pipeline,
    __version__,
    decode_image,
    decode_image_file,
    evaluate,
    frame_order,
    search_shards,
)

__all__ = [
    "CamalError",
    "Database",
    "Encoder",
    "IMAGE_EXTENSIONS",
    "IMAGE_SCHEMAS",
    "Pipeline",
    "decode_image",
    "decode_image_file",
    "evaluate",
    "frame_order",
    "search_shards",
    "__version__",
]
