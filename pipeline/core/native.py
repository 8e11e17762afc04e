"""Native libraries that wheels expect from the system.

open3d's Linux wheels link against libusb-1.0 (for its RealSense support), which minimal Debian and
Ubuntu images do not ship. The `libusb-package` wheel carries a copy; loading it once with
RTLD_GLOBAL satisfies open3d's dependency by soname, so `pip install` alone gives a working open3d.
"""

from __future__ import annotations

import ctypes
import os


def ensure_native_libraries() -> None:
    """Load libusb-1.0 from the system or, failing that, from the libusb-package wheel."""
    try:
        ctypes.CDLL("libusb-1.0.so.0", mode=ctypes.RTLD_GLOBAL)
        return
    except OSError:
        pass
    try:
        import libusb_package  # optional: only where the system has no libusb (Linux wheels)
    except ImportError:
        return  # open3d will say what is missing when it is imported
    path = os.path.join(os.path.dirname(libusb_package.__file__), "libusb-1.0.so")
    if os.path.exists(path):
        ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
