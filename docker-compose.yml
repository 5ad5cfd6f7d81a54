# Server, lossy-link proxy and client as containers. The services are filled in
# by the streaming issue; for now this only declares the project's network.
version: "3.8"
networks:
  sgi:
    driver: bridge
services: {}
