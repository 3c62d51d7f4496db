"""Pictures of the language field (pca-viz)."""
