"""processing/hdr"""
