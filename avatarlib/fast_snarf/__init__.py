"""Fast-SNARF (Chen et al. 2023): SNARF's search on a voxel grid of skinning weights.

    weight_grid  skinning weights on a voxel grid, fixed from the body or learned
    search       the voxel search, in PyTorch: FastSnarf and its pieces
    kernel       the same search as one fused C++ loop (:mod:`avatarlib.extensions` builds it)

AG3D's deformer uses it; it uses SNARF's search for its definitions and the body.
"""
