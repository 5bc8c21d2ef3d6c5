"""rhcast.sim"""
