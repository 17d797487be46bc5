"""The operator's page: the rig's live state in a browser (docs/operator-page.md).

``server.PageServer`` serves it for a running daemon (``lightrig daemon --http``) or for a finished
products directory or a daemon's OUT (``lightrig view``); ``source`` reads what the page shows,
``images`` turns products into the page's float images, ``balls`` renders the reference balls and
``access`` decides who may look.
"""
