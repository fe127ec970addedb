"""The web app (static files built from web/) and the offline API docs."""
