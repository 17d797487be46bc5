"""processing/sphere"""
