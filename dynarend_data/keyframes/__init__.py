"""keyframes stage."""
