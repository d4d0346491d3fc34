"""The body: a SMPL-shaped body model, its kinematics and linear blend skinning.

    model           BodyModel: shape and pose to vertices, joints and bones (SMPL Eq. 1-4)
    kinematics      forward kinematics on the kinematic tree
    lbs             linear blend skinning and its inverse
    vertex_weights  the body's skinning weights anywhere in space, from its vertices
    smpl_io         SMPL's file format, read and written without chumpy
    mocap           motion capture in AMASS's format

Every system builds on these; they import nothing from the others.
"""
