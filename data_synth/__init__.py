"""data_synth: the stick-figure world (body model, identities, poses, scans) of the course."""
