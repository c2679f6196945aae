"""DFPE Studio: the viser annotation app. It calls dfpe, never the reverse."""
