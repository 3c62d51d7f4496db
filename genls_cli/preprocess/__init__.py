"""Preprocessing: SAM hierarchical masks, LangSplat's mask filter, CLIP features per mask."""
