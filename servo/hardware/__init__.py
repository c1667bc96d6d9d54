"""Hardware backends: one module per vendor library, each implementing a role of
:mod:`servo.devices`.

- :mod:`servo.hardware.pairing`: :class:`~servo.hardware.pairing.PairedCameras`, the
  :class:`~servo.devices.CameraSet` that pairs one or two :class:`~servo.devices.Camera` by
  timestamp (no vendor library).
- :mod:`servo.hardware.opencv`: ``cv2.VideoCapture`` devices (V4L2/UVC), video files and image
  folders.
- :mod:`servo.hardware.pylon`: Basler cameras through ``pypylon`` (and pylon's emulated cameras).
- :mod:`servo.hardware.aravis`: GenICam cameras through Aravis (PyGObject).
- :mod:`servo.hardware.template`: what a new camera or mirror backend implements.

Vendor libraries (``pypylon``, ``gi``/Aravis, ``nidaqmx``, ``pipython``) are imported lazily,
inside the functions and constructors that need them, so ``import servo.hardware.<x>`` works
on a machine without them; a missing library is a ``RuntimeError`` naming what to install,
raised when a device is opened. Nothing in this package is imported by the simulated bench.
"""
