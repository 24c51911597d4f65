"""The reference feed: a site's purchased curve on the bus (`evfleet reference-feed`)."""
