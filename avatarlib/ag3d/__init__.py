"""AG3D (Dong et al. 2023): a 3D-aware GAN of clothed people, learned from images.

    triplane          three axis-aligned feature planes and their decoder (EG3D)
    generator         a latent code to canonical triplanes, and the 2x super-resolution
    body_sdf          the body's signed distance in canonical space, the geometric prior
    deformer          posed points to canonical ones, with the body's weights
    volume_rendering  density along rays to pixels (NeRF, EG3D)
    model             AG3D: the generator, deformer and renderer together
    discriminator     the image, normal-map and face discriminators and their inputs
    training          the adversarial training, in Eq. 1's form or AG3D's code's

Built on Fast-SNARF (:mod:`avatarlib.fast_snarf`), SNARF and the body.
"""
