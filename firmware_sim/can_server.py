"""The stand-in's CAN server: python-can-remote's, for a rig with CAN drives. Its own module so
that python-can (whose import takes seconds: it loads every log format's library) is imported
only by a stand-in that has CAN drives."""

import sys

from can_remote import RemoteServer


class CanServer(RemoteServer):
    """python-can-remote's server, quiet about a client that vanished: a killed host ends its
    connection with an OSError in can_remote's handler thread, which is expected here."""

    def handle_error(self, request, client_address):
        if not isinstance(sys.exc_info()[1], OSError):
            super().handle_error(request, client_address)
