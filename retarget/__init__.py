"""Demo → episode: kinematic reference (IK), SPIDER physics optimization, evaluation."""
