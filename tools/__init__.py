"""rhcast.tools"""
