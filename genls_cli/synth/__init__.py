"""Procedural synthetic scenes rendered by an analytic ray caster (``genls synth``)."""
