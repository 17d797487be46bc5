"""processing/bake"""
