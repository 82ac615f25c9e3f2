"""The 21-keypoint hand skeleton every stage shares (MediaPipe / MANO-OpenPose order).

0 wrist; 1-4 thumb CMC, MCP, IP, tip; 5-8 index MCP, PIP, DIP, tip; 9-12 middle; 13-16 ring;
17-20 pinky (MCP, PIP, DIP, tip).
"""
from __future__ import annotations

NUM_KEYPOINTS = 21
KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)
# MediaPipe's hand connections (parent, child)
BONES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11),
    (11, 12), (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20),
)
# the palm's outline: wrist, thumb CMC and the four finger MCPs
PALM: tuple[int, ...] = (0, 1, 5, 9, 13, 17)
WRIST, THUMB_TIP, INDEX_TIP = 0, 4, 8
