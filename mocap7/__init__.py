"""mocap7: seven 6-DoF magnetic trackers to full-body character animation.

The library (no click in it). Data flows one way:

    bytes -> log (.m7) -> sensor streams -> cleaned streams -> calibration
          -> motion on a character -> file (BVH / glTF)
"""
__version__ = "0.1.0"
