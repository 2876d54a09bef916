"""Deployment: the exported policy folder, its HTTP server and client."""
