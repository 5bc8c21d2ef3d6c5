"""rhcast.logs"""
