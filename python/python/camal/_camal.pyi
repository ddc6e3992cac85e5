"""Type stubs of camal's extension module (see camal/__init__.py)."""

from os import PathLike
from typing import Any, Literal, Optional, Sequence, Union, overload

import numpy as np
import numpy.typing as npt

__version__: str

class CamalError(Exception):
    """An error of camal, with the CLI's message (the file and what is wrong)."""

class Pipeline:
    """A pipeline file, resolved with overrides, with its model loaded."""

    @staticmethod
    def load(path: Union[str, PathLike[str]], **overrides: Any) -> "Pipeline":
        """Loads a pipeline file; keyword arguments override it as the CLI's options do:
        reference, query, ground_truth, tolerance, output, model, topics, start, end,
        every, stamp ("log-time" or "header"), no_sequence, lag."""
    def encoder(self, threads: Optional[int] = None) -> "Encoder":
        """The pipeline's encoder: its codebook (the named file, or trained on the
        reference traverse and cached in the output directory, as the CLI does) and its
        projection, when the pipeline has one."""
    def write_map(
        self,
        path: Union[str, PathLike[str]],
        descriptors: npt.NDArray[np.float32],
        stamps_ns: Sequence[int],
        names: Optional[Sequence[str]] = None,
        frame_indices: Optional[Sequence[int]] = None,
        shards: int = 1,
    ) -> list[str]:
        """Writes a map of this pipeline (what `camal index` writes, `--shards N`
        included) from an encoder's descriptors and frame metadata; returns the files."""
    def match_encoded(
        self,
        query: Union[str, PathLike[str]],
        descriptors: npt.NDArray[np.float32],
        stamps_ns: Sequence[int],
        results: Union[str, PathLike[str]],
        databases: Optional[Sequence[Union[str, PathLike[str]]]] = None,
        names: Optional[Sequence[str]] = None,
        frame_indices: Optional[Sequence[int]] = None,
        times: Optional[npt.NDArray[np.float64]] = None,
        attention: Optional[Sequence[bytes]] = None,
    ) -> dict[str, Any]:
        """`camal match` on a query log encoded elsewhere (frames in order): matches
        against the map (one database or its shards), runs the sequence stage, writes
        matches.csv, results.mcap and summary.json into `results`; returns the summary."""
    @property
    def path(self) -> str: ...
    @property
    def layers(self) -> list[str]: ...
    @property
    def model(self) -> str: ...

class Encoder:
    """Images in, descriptors out, with the CLI's stages and numerics."""

    @overload
    def encode(
        self, images: Union[npt.NDArray[np.uint8], Sequence[npt.NDArray[np.uint8]]], details: Literal[False] = False
    ) -> npt.NDArray[np.float32]: ...
    @overload
    def encode(
        self, images: Union[npt.NDArray[np.uint8], Sequence[npt.NDArray[np.uint8]]], details: Literal[True]
    ) -> dict[str, Any]:
        """Encodes a uint8 array (N, H, W, 3), or a list of (H, W, 3) arrays of any
        sizes, to float32 descriptors (N, D); with `details`, a dict of `descriptors`,
        `stage_times` (float64 (N, 3) ms: cnn, regions, vlad) and `attention` (each
        frame's heatmap, JPEG bytes). Releases the GIL while it works."""
    @property
    def dim(self) -> int: ...

def decode_image(
    schema_name: str, message_encoding: str, data: bytes, schema_encoding: Optional[str] = None
) -> npt.NDArray[np.uint8]:
    """Decodes one image message's bytes (ROS 1/2 sensor_msgs Image and CompressedImage,
    Foxglove RawImage and CompressedImage in protobuf or JSON) to RGB8 (H, W, 3)."""

def decode_image_file(data: bytes, name: str = "image") -> npt.NDArray[np.uint8]:
    """Decodes an image file's bytes (PNG or JPEG, as in an image folder) to RGB8
    (H, W, 3) with the CLI's decoder (EXIF orientation applied)."""

class Database:
    """A reference database (map), memory-mapped when opened from a file."""

    @staticmethod
    def open(path: Union[str, PathLike[str]]) -> "Database":
        """Opens a file written by `camal index` or Database.save; every row checked."""
    @staticmethod
    def build(
        descriptors: npt.NDArray[np.float32],
        stamps_ns: Optional[Sequence[int]] = None,
        names: Optional[Sequence[str]] = None,
        frame_indices: Optional[Sequence[int]] = None,
        storage: str = "f16",
    ) -> "Database":
        """Builds a database from unit-length descriptors (N, D) and frame metadata."""
    def save(self, path: Union[str, PathLike[str]]) -> None:
        """Writes the database atomically."""
    def search(
        self, queries: npt.NDArray[np.float32], k: int = 10
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
        """The k best references of each query (M, D) as `camal match` ranks them:
        (indices, scores), each (M, k); indices are traverse positions."""
    def descriptors(self) -> npt.NDArray[np.float32]:
        """The stored descriptors, widened to float32 (N, D)."""
    def __len__(self) -> int: ...
    @property
    def dim(self) -> int: ...
    @property
    def stamps_ns(self) -> list[int]: ...
    @property
    def names(self) -> list[str]: ...
    @property
    def frame_indices(self) -> list[int]: ...

def evaluate(
    top: Sequence[Sequence[int]],
    best_scores: Sequence[float],
    references: int,
    tolerance: Optional[int] = None,
    truth: Optional[Sequence[Sequence[int]]] = None,
) -> dict[str, Any]:
    """Recall@N (1, 5, 10), AUC-PR, extended precision and the PR curve, with the
    ground truth as a tolerance or per-query lists of correct references."""
