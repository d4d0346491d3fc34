"""The main job: gDNA trained on the stick-figure world, sampled, reposed and rendered."""
