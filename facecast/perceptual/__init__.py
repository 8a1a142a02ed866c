"""perceptual"""
