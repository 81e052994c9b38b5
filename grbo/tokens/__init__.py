"""grbo.tokens: motion-token vocabularies, the trajectory <-> token matcher, and map segments.

- ``MotionVocab`` (``vocab.py``): per-type token trajectories and canonical box contours; save/load.
- ``build_vocab`` / ``BuildConfig`` (``build.py``): k-disk clustering of logged 0.5 s windows.
- ``tokenize`` / ``detokenize`` / ``best_token`` / ``end_poses`` (``match.py``): rolling matching.
- ``segment_map`` / ``MapTokens`` (``map_tokens.py``): 5 m map polyline segments.
"""

from grbo.tokens.build import BuildConfig, build_vocab
from grbo.tokens.map_tokens import MapTokens, segment_map
from grbo.tokens.match import (
    AgentTokens,
    PreparedTracks,
    best_token,
    clean_heading,
    detokenize,
    end_poses,
    prepare_tracks,
    tokenize,
    tokenize_tracks,
)
from grbo.tokens.vocab import MotionVocab, token_type

__all__ = [
    "AgentTokens", "BuildConfig", "MapTokens", "MotionVocab", "PreparedTracks", "best_token", "build_vocab",
    "clean_heading", "detokenize", "end_poses", "prepare_tracks", "segment_map", "token_type", "tokenize",
    "tokenize_tracks",
]
