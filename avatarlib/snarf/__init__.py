"""SNARF (Chen et al. 2021): skinning learned in canonical space, and its correspondence search.

    search          which canonical points forward skinning sends to a posed point (Sec. 3.3)
    broyden         Broyden's method for many small root-finding problems at once
    skinning_field  the forward skinning field: canonical point -> bone weights (Sec. 3.2)
    aggregation     the max over a posed point's canonical candidates (Sec. 3.4)
    occupancy       occupancy networks, the shape SNARF and gDNA learn
    sampling        training points near scans and in their box
    avatar          one subject's animatable avatar learned from posed scans

Imports run one way: snarf uses the body; gDNA and Fast-SNARF use snarf.
"""
