"""rhcast.comms"""
