"""The flat layout's one definition: numpy dtype, OpenCL struct and triangle packing agree."""

import numpy as np

from rayfarm.bvh_cache.layout import (
    NODE_BYTES,
    NODE_DTYPE,
    NODE_WORD_BMAX,
    NODE_WORD_BMIN,
    NODE_WORD_COUNT,
    NODE_WORD_EXTRA,
    TRIANGLE_FLOATS,
    leaves_in_subtree,
    opencl_defines,
    pack_triangles,
)

PROBE = """
__kernel void probe(__global uint *out)
{
    rf_node n;
    char *base = (char *)&n;
    out[0] = sizeof(rf_node);
    out[1] = (uint)((char *)&n.bmin[0] - base);
    out[2] = (uint)((char *)&n.node_count - base);
    out[3] = (uint)((char *)&n.bmax[0] - base);
    out[4] = (uint)((char *)&n.extra - base);
    out[5] = RF_NODE_BYTES;
}
"""


def test_numpy_node_is_32_bytes_with_word_offsets():
    assert NODE_DTYPE.itemsize == NODE_BYTES == 32
    fields = NODE_DTYPE.fields
    assert fields["bmin"][1] == 4 * NODE_WORD_BMIN == 0
    assert fields["node_count"][1] == 4 * NODE_WORD_COUNT == 12
    assert fields["bmax"][1] == 4 * NODE_WORD_BMAX == 16
    assert fields["extra"][1] == 4 * NODE_WORD_EXTRA == 28


def test_opencl_struct_matches_numpy_dtype():
    import pyopencl as cl

    from rayfarm.kernels.device import build_program, get_device, get_queue

    device = get_device()
    program = build_program(device, opencl_defines() + PROBE)
    queue = get_queue(device)
    out = np.zeros(6, np.uint32)
    buf = cl.Buffer(queue.context, cl.mem_flags.WRITE_ONLY, out.nbytes)
    cl.Kernel(program, "probe")(queue, (1,), (1,), buf)
    cl.enqueue_copy(queue, out, buf)
    offsets = [NODE_DTYPE.fields[f][1] for f in ("bmin", "node_count", "bmax", "extra")]
    assert out.tolist() == [NODE_DTYPE.itemsize, *offsets, NODE_BYTES]


def test_pack_triangles_pads_to_three_float4():
    tris = np.arange(2 * 9, dtype=np.float32).reshape(2, 3, 3)
    packed = pack_triangles(tris)
    assert packed.shape == (2, TRIANGLE_FLOATS) and packed.dtype == np.float32
    as4 = packed.reshape(2, 3, 4)
    assert np.array_equal(as4[:, :, :3], tris)
    assert np.all(as4[:, :, 3] == 0)


def test_leaves_in_subtree_is_the_seeds_rule():
    # a subtree of n leaves has 2n - 1 nodes; the seed's example: 5 nodes hold 3
    counts = np.array([1, 3, 5, 7, 199])
    assert leaves_in_subtree(counts).tolist() == [1, 2, 3, 4, 100]
    assert leaves_in_subtree(5) == 3
