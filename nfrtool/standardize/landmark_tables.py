"""Landmark index tables: MediaPipe's canonical 468-point Face Mesh against named points and the
Multi-PIE 68 (:mod:`nfrtool.standardize.landmarks` reads them; left/right are the subject's own)."""
from __future__ import annotations

__all__ = ["NAMED_INDICES", "MULTIPIE_68", "MULTIPIE_LINES_68", "SYMMETRIC_PAIRS"]

# MediaPipe canonical Face Mesh indices (face_mesh_connections.py: FACEMESH_LEFT_EYE,
# FACEMESH_RIGHT_EYE, FACEMESH_LIPS). Subject's own left/right.
NAMED_INDICES: dict[str, tuple[int, ...]] = {
    "eye_outer_right": (33,),
    "eye_inner_right": (133,),
    "eye_inner_left": (362,),
    "eye_outer_left": (263,),
    "mouth_right": (61,),
    "mouth_left": (291,),
    "nose_tip": (4,),           # pronasale: most protruding nose point of the canonical mesh
    "chin": (152,),
    "upper_lip_top": (0,),        # outer contour, midline
    "lower_lip_bottom": (17,),    # outer contour, midline
    "between_eyes": (168,),       # nasion region
    # inner lip contours, subject's right corner (78) -> left corner (308)
    "upper_lip_line": (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308),
    "lower_lip_line": (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308),
    # outer lip contours, right corner (61) -> left corner (291)
    "upper_lip_outer": (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291),
    "lower_lip_outer": (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291),
    # eyelid margins, outer corner -> inner corner
    "right_upper_lid": (33, 246, 161, 160, 159, 158, 157, 173, 133),
    "right_lower_lid": (33, 7, 163, 144, 145, 153, 154, 155, 133),
    "left_upper_lid": (263, 466, 388, 387, 386, 385, 384, 398, 362),
    "left_lower_lid": (263, 249, 390, 373, 374, 380, 381, 382, 362),
}


#: MediaPipe index -> Multi-PIE 68-point index (0-based) of the landmarks both tables name: eye and
#: mouth corners, nose tip, chin, lip midlines, top of the nose bridge
MULTIPIE_68: dict[int, int] = {33: 36, 133: 39, 362: 42, 263: 45, 61: 48, 291: 54, 4: 30, 152: 8, 0: 51, 17: 57,
                               168: 27}

#: MediaPipe index -> Multi-PIE 68 index for the lid, lip and nose lines the ICT fit is pulled to
#: (:meth:`FaceLandmarks.as_68` ``lines=True``): the widely used MediaPipe-to-dlib table, without its
#: jaw contour and brows, whose definitions differ between the two (on MediaPipe's canonical face
#: aligned to ICT's neutral: jaw 6-19 mm, brows 3-9 mm apart; eyes 1-5 mm, lips 1-6 mm)
MULTIPIE_LINES_68: dict[int, int] = {
    **MULTIPIE_68, 197: 28, 5: 29, 2: 33,
    160: 37, 158: 38, 153: 40, 144: 41, 385: 43, 387: 44, 373: 46, 380: 47,
    39: 49, 37: 50, 267: 52, 269: 53, 405: 55, 314: 56, 84: 58, 181: 59,
    78: 60, 82: 61, 13: 62, 312: 63, 308: 64, 317: 65, 14: 66, 87: 67}


#: mirror-symmetric landmark pairs (subject's right, left): eyes, brows, lips, nose, cheeks, jaw contour
SYMMETRIC_PAIRS: tuple[tuple[int, int], ...] = (
    (33, 263), (133, 362), (159, 386), (145, 374), (70, 300), (105, 334), (107, 336),
    (61, 291), (78, 308), (40, 270), (91, 321), (98, 327), (64, 294), (129, 358), (48, 278),
    (50, 280), (205, 425), (234, 454), (127, 356), (93, 323), (132, 361), (58, 288),
    (172, 397), (136, 365), (150, 379), (149, 378), (176, 400), (148, 377),
)
