"""PhysiFlow's own upper systems: a CVAE System 2 over semantic-motion latents with a
SigLIP-trained image encoder, and a Gemma-based latent flow-matching System 1."""
