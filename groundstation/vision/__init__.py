"""Range from a camera: fiducial markers on the target, detected with OpenCV (issue 13).

Layer ``vision``: above ``config``/``wire``/``core``, below ``sitl`` (the SITL camera renders the
marker bodies described here) and the drivers that publish the ranges. Importing this package
imports nothing; its modules import ``cv2`` (the ``camera`` extra) where they need it.
"""
