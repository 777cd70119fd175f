"""Array operations below the network: jax only, no flax module state.

`jaxskel.ops.conv3d`: the hourglass's 3D convolution in its shipped formulations ("xla",
"wide_out"; `conv3d.conv3d`).  Nothing is re-exported here: a `conv3d` function would shadow
the module of the same name.
"""
