"""The dashboard's page (HTML, JS, CSS): package data of cropnav, served by cropnav.dashboard.server."""
