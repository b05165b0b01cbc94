"""The wire interface: topics, ROS 2 messages in CDR over Zenoh, and MCAP logs.

The agent, the dashboard and the tools all speak through this package; none
of them builds a Zenoh config or touches message bytes themselves.
"""

from ._bus import Bus, Publisher, Reply, Server, Subscription
from ._config import DEFAULT_ENDPOINT, config_dict, open_session, zenoh_config
from ._images import as_logged
from ._log import (
    BusRecorder,
    EpisodeMetadata,
    LogError,
    LogHead,
    LogMessage,
    LogReader,
    Recorder,
    TopicIndex,
    normalise_type,
    read_head,
    software_version,
)
from ._messages import (
    BASE_FRAME,
    ODOM_FRAME,
    PlanView,
    agent_status_message,
    camera_info_message,
    camera_model_from_info,
    color_message,
    decode_color,
    decode_depth,
    depth_message,
    drive_message,
    empty_request,
    goal_request,
    header,
    imu_message,
    odom_message,
    plan_message,
    plan_view,
    reading_messages,
    recording_request,
    reset_request,
    set_mode_request,
    stamp,
    stamp_seconds,
    teleop_message,
    tf_static_message,
)
from ._topics import DEFAULT_ROBOT, SERVICES, TOPICS, Service, Topic
from ._types import deserialize, msg_type, msgdef, serialize, typestore

__all__ = [name for name in dir() if not name.startswith("_")]
