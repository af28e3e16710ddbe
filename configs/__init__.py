"""Training configs (`get_config()` in each); default.py and scannet.py are the bases."""
