"""processing/formats"""
