"""Serving policies to robots: the wire format, the server and (in ``fourdvla.client``) the
client. Importing this package pulls in no torch: the client shares ``wire`` with the server."""
