"""What makes episode logs rosbag2 bags: QoS, type hashes, /tf and metadata.yaml.

``ros2 bag`` and rosbags' rosbag2 reader open a *folder* whose
``metadata.yaml`` lists the storage files; its MCAP storage also reads each
channel's ``offered_qos_profiles`` (so ``ros2 bag play`` republishes
tf_static latched) and ``topic_type_hash`` metadata. Both are written here the
way rosbag2 writes them (metadata version 9, Jazzy and Kilted), through
rosbags' own QoS types and dumper.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2.metadata import dump_qos_v9
from ruamel.yaml import YAML

from ._topics import TOPICS, Topic
from ._types import typestore

__all__ = [
    "BAG_METADATA",
    "BAG_VERSION",
    "TF",
    "channel_metadata",
    "offered_qos",
    "qos_yaml",
    "type_hash",
    "write_bag_metadata",
]

# odom -> base_link from the VIO: not on the agent's bus (every consumer derives it
# from odom), but in every log so that tools place the robot without a plugin.
TF = Topic("tf", "tf2_msgs/msg/TFMessage", 30.0)

BAG_METADATA = "metadata.yaml"
BAG_VERSION = 9  # rosbag2 0.26 (Jazzy) and 0.32 (Kilted): QoS as a YAML list, ros_distro
_ZERO = QosTime(0, 0)  # deadline, lifespan, lease: rclcpp's "default" (none)


def offered_qos(topic: Topic) -> list[Qos]:
    """The QoS the agent offers on ``topic``: reliable and volatile, but tf_static
    transient local with depth 1 (tf2's static broadcaster: a late subscriber
    still gets the camera's pose) and /tf depth 100 (tf2's broadcaster)."""
    if topic.name == TOPICS.TF_STATIC.name:
        depth, durability = 1, QosDurability.TRANSIENT_LOCAL
    else:
        depth, durability = (100 if topic.name == TF.name else 10), QosDurability.VOLATILE
    return [
        Qos(
            QosHistory.KEEP_LAST,
            depth,
            QosReliability.RELIABLE,
            durability,
            _ZERO,
            _ZERO,
            QosLiveliness.AUTOMATIC,
            _ZERO,
            False,
        )
    ]


def _yaml() -> YAML:
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    return yaml


def qos_yaml(topic: Topic) -> str:
    """``offered_qos_profiles`` as rosbag2 stores it in an MCAP channel's metadata."""
    out = io.StringIO()
    _yaml().dump(dump_qos_v9(offered_qos(topic)), out)
    return out.getvalue().strip()


def type_hash(typename: str) -> str:
    """The type's RIHS01 hash (``RIHS01_<sha256 hex>``), as ROS 2 Iron and later compute it."""
    return str(typestore().hash_rihs01(typename))


def channel_metadata(topic: Topic) -> dict[str, str]:
    """An MCAP channel's metadata, the keys rosbag2's MCAP storage writes."""
    return {"offered_qos_profiles": qos_yaml(topic), "topic_type_hash": type_hash(topic.typename)}


def write_bag_metadata(
    folder: str | os.PathLike,
    infos: list[dict[str, Any]],
    *,
    skipped: Iterable[str] = (),
    custom: dict[str, str] | None = None,
) -> Path | None:
    """Write ``folder/metadata.yaml`` for the episode files described by ``infos``
    (``wire._log.file_summary``: one bag, each episode a storage file, in the
    order given). ``skipped``: files without a summary (a recorder that was
    killed), named in ``custom_data``. None when ``infos`` is empty."""
    folder = Path(folder)
    skipped = list(skipped)
    if not infos:
        return None
    topics: dict[str, dict[str, Any]] = {}
    for info in infos:
        for name, t in info["topics"].items():
            entry = topics.setdefault(name, {**t, "count": 0})
            entry["count"] += t["count"]
    counted = [i for i in infos if i["count"]]
    start = min((i["start"] for i in counted), default=0)
    end = max((i["start"] + i["duration"] for i in counted), default=0)
    custom_data = dict(custom or {})
    if skipped:
        custom_data["cropnav.unindexed_files"] = ",".join(skipped)
    metadata = {
        "rosbag2_bagfile_information": {
            "version": BAG_VERSION,
            "storage_identifier": "mcap",
            "relative_file_paths": [i["path"] for i in infos],
            "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(i["count"] for i in infos),
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": name,
                        "type": t["type"],
                        "serialization_format": "cdr",
                        # the profiles as a list (version 9), from the channel's YAML text
                        "offered_qos_profiles": YAML(typ="safe").load(t["qos"]) if t["qos"] else [],
                        "type_description_hash": t["hash"],
                    },
                    "message_count": t["count"],
                }
                for name, t in sorted(topics.items())
            ],
            "compression_format": "",
            "compression_mode": "",  # MCAP compresses its chunks itself (zstd)
            "files": [
                {
                    "path": i["path"],
                    "starting_time": {"nanoseconds_since_epoch": i["start"]},
                    "duration": {"nanoseconds": i["duration"]},
                    "message_count": i["count"],
                }
                for i in infos
            ],
            "custom_data": custom_data or None,
            "ros_distro": "jazzy",
        }
    }
    out = io.StringIO()
    _yaml().dump(metadata, out)
    path = folder / BAG_METADATA
    tmp = folder / f".{BAG_METADATA}.tmp"
    tmp.write_text(out.getvalue())
    os.replace(tmp, path)
    return path
