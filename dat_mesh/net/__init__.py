"""The network as the processes see it: the transport (zenoh sessions, subscriptions,
liveliness, and an in-memory twin with the same interface), every zenoh configuration, a
run's identities (certificates, access-control lists), the authenticated run metadata, and
network namespaces with nftables faults for packet-level drills.
"""
