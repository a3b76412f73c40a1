"""AnyTalk-RT: speech -> talk-landmark features -> blendshape weights for any character.

The core package (this folder) holds rigs, ARKit names, landmarks, homography and the
AnyTalk solver. It imports numpy/scipy only (OpenCV lazily): never torch.
"""
__version__ = "0.1.0"
