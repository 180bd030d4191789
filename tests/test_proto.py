"""The generated Python of the contracts must be exactly what ``proto/`` produces today."""

from pathlib import Path

from trisystem import protogen

GENERATED = protogen.ROOT / "trisystem" / "v1"


def test_generated_code_is_fresh(tmp_path: Path) -> None:
    fresh = {p.name: p.read_bytes() for p in protogen.generate(tmp_path)}
    on_disk = {p.name: p.read_bytes() for p in GENERATED.glob("*_pb2*.py*")}
    assert fresh, "protoc generated nothing"
    assert sorted(on_disk) == sorted(fresh), "generated files differ from the .proto set: run `make proto`"
    stale = sorted(name for name in fresh if on_disk[name] != fresh[name])
    assert not stale, f"trisystem/v1 is stale for {stale}: run `make proto`"


def test_every_contract_has_a_service_and_describe() -> None:
    from trisystem.v1 import brain_pb2, cerebellum_pb2, critic_pb2

    for module, name in ((brain_pb2, "Brain"), (cerebellum_pb2, "Cerebellum"), (critic_pb2, "Critic")):
        methods = {m.name for m in module.DESCRIPTOR.services_by_name[name].methods}
        assert "Describe" in methods
