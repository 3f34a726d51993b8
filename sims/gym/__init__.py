"""The Gymnasium suite (``gym:<id>``): Gymnasium's own MuJoCo environments with their arm
driven by the project's QP tracker; today Pusher-v5 (``pusher``, its expert in ``pusher_expert``)."""
