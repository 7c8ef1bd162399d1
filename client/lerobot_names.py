"""LeRobotDataset's names, one definition for the writer (``sim_robot.lerobot_dataset``) and the reader
(``training.lerobot_dataset``): the bookkeeping columns every dataset carries, and how an observation key
becomes a feature name and back. Standard library only."""

from typing import Dict, Optional

#: the per-frame bookkeeping columns every LeRobotDataset carries (lerobot.utils.constants.DEFAULT_FEATURES)
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
DEFAULT_CHUNKS_SIZE = 1000  # files per chunk directory, LeRobot's default (v2.1 datasets may omit it)
#: what a collection knew beyond the format (task, control rate, seeds tried, DART std); LeRobot ignores it
COLLECTION_FILE = "meta/collection.json"
CAMERA_PREFIX = "observation.images."
OBSERVATION_PREFIX = "observation."


def feature_name(key: str, image: bool) -> str:
    """The LeRobot feature that holds observation key ``key``: a camera K is ``observation.images.K``, any other
    key K ``observation.K``, and ``action`` stays ``action``."""
    if key == "action":
        return key
    return (CAMERA_PREFIX if image else OBSERVATION_PREFIX) + key


def feature_key(feature: str, rename: Optional[Dict[str, str]] = None) -> str:
    """The observation key of a LeRobot feature, the inverse of :func:`feature_name`: ``rename``'s choice, else the
    name without its ``observation.images.`` or ``observation.`` prefix (dots become underscores)."""
    if rename and feature in rename:
        return rename[feature]
    for prefix in (CAMERA_PREFIX, OBSERVATION_PREFIX):
        if feature.startswith(prefix):
            return feature[len(prefix) :].replace(".", "_")
    return feature.replace(".", "_")
