"""Vision-language-action models (text §4): ViT(image) + language model(instruction) +
MLP(state) -> multimodal transformer -> actions, with OpenVLA-style action tokens and a
pi0.5-style flow-matching action expert."""
