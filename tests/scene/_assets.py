"""Helpers the scene tests share: writing images with OpenImageIO, the sRGB formula
written out independently of rayfarm's, and a Blender-style PLY."""

import numpy as np
import OpenImageIO as oiio


def srgb_decode(code: int, bits: int) -> float:
    """The IEC 61966-2-1 decoding of one integer code, in plain Python floats."""
    c = code / (2**bits - 1)
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def write_image(path, pixels, unassociated=True):
    """``pixels`` (h, w, c) written with OpenImageIO as they are (alpha not premultiplied)."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, {np.uint8: "uint8", np.uint16: "uint16", np.float32: "float"}[pixels.dtype.type])
    if unassociated:
        spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), oiio.geterror()
    assert out.write_image(pixels), out.geterror()
    out.close()
    return path


# A unit quad as Blender's PLY exporter writes it (normals, s/t, 8-bit RGBA per vertex).
BLENDER_PLY = """ply
format ascii 1.0
comment Created by Blender 4.1.0 - www.blender.org
element vertex 4
property float x
property float y
property float z
property float nx
property float ny
property float nz
property float s
property float t
property uchar red
property uchar green
property uchar blue
property uchar alpha
element face 2
property list uchar uint vertex_indices
end_header
0 0 0 0 0 1 0.0 0.0 255 0 0 255
1 0 0 0 0 1 1.0 0.0 0 255 0 255
1 1 0 0 0 1 1.0 1.0 0 0 255 255
0 1 0 0 0 1 0.0 0.5 128 64 32 10
3 0 1 2
3 0 2 3
"""
