"""The request's camera images: decoding and validation live in the runtime
(:mod:`viik.inference.images`), which the CLI and the benchmarks share; the web layer uses
them from there."""

from viik.inference.images import ImageError, cache_key, decode_base64_views, decode_views, rig_digest

__all__ = ["ImageError", "decode_base64_views", "decode_views", "cache_key", "rig_digest"]
