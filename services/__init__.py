"""rthm services: each one stage of the loop (or the rig, or the logger) over Zenoh, one OS
process each or several in a group (``rthm service a+b``); the launcher starts them."""
