"""motionparallax"""
