"""gDNA (Chen et al. 2022): a generative model of clothed people, learned from posed scans.

    latent_codes  auto-decoding: one learned code per training scan (DeepSDF)
    generator     a shape code to a feature volume over the canonical body
    warp          the canonical body of size beta to the shape-neutral body
    coarse        the coarse stage: the occupancy of many people, one pose each (Sec. 3)
    detail        the detail stage: surface normals with a detail code, adversarial (supp. 1.2)
    raymarch      ray marching an occupancy field to its surface (the detail stage's pixels)
    spectrum      the radial power spectrum of normal maps: the detail's wavelengths

Built on SNARF (:mod:`avatarlib.snarf`) and the body.
"""
