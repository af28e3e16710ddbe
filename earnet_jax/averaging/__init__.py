"""Rotation averaging: CARA on dense image sets (`dense`), on edge lists of large scenes
(`sparse`), and the options both share (`options`)."""
