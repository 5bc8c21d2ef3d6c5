"""rhcast.control"""
