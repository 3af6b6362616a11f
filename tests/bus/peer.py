"""A second process for the bus tests: ``python tests/bus/peer.py ROLE ENDPOINT ROBOT [N]``.

Roles: ``pub`` publishes N JointState messages at 200 Hz; ``frames`` N 64x48 RGB frames (shared
memory); ``rpc`` serves an echo queryable and a liveliness token until killed; ``alive`` only holds
a token until killed. It prints READY when its entities are declared.
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from shared.bus.config import BusConfig  # noqa: E402
from shared.bus.node import Node  # noqa: E402
from shared.schemas import CameraFrameMeta, JointState, RpcReply  # noqa: E402

role, endpoint, robot = sys.argv[1], sys.argv[2], sys.argv[3]
n = int(sys.argv[4]) if len(sys.argv) > 4 else 50
node = Node("peer", BusConfig(connect=(endpoint,), robot_id=robot), instance=f"peer-{role}")
t = node.topics
if role == "pub":
    pub = node.publisher(t.joint_state, JointState)
    print("READY", flush=True)
    time.sleep(0.5)
    for i in range(n):
        pub.put(JointState(seq=i, position=np.full(26, i, float), velocity=np.zeros(26)))
        time.sleep(0.005)
    time.sleep(0.3)
elif role == "frames":
    pub = node.frame_publisher(t.camera_rgb("head"))
    print("READY", flush=True)
    time.sleep(0.5)
    for i in range(n):
        img = np.full((48, 64, 3), i % 256, np.uint8)
        pub.put(img, CameraFrameMeta(seq=i, camera="head", width=64, height=48, encoding="rgb8", K=np.eye(3)))
        time.sleep(0.01)
    time.sleep(0.3)
elif role in ("rpc", "alive"):
    if role == "rpc":
        node.queryable(t.rpc("peer"), lambda req: RpcReply(ok=True, result={"method": req.method, "echo": req.params}))
    node.declare_alive()
    print("READY", flush=True)
    while True:
        time.sleep(1)
node.close()
