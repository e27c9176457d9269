"""Import open3d, loading its libusb dependency first when the system lacks it.

open3d's shared library links against ``libusb-1.0``. Machines without the system
package can still import it: the ``libusb-package`` wheel ships the library, and
loading it with ``RTLD_GLOBAL`` before ``import open3d`` satisfies the link.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def open3d():
    """Return the imported ``open3d`` module.

    Raises
    ------
    ImportError
        When open3d is not installed, or libusb can be found neither on the
        system nor in ``libusb-package``.
    """
    if ctypes.util.find_library("usb-1.0") is None:
        try:
            import libusb_package

            path = libusb_package.get_library_path()
            if path is not None:
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
        except ImportError:  # fall through: the import below reports what is missing
            pass
    import open3d as o3d

    return o3d
