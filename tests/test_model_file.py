"""A model file that is other XML (an IK setup, a marker set) is refused naming the file before
OpenSim reads it: OpenSim loads such a file as an empty model without complaint, and ingest then
failed with an IndexError far from the file (hostile round 21, osim_other_xml)."""

import pytest

from pipeline.models import data, model
from pipeline.errors import PipelineError


@pytest.mark.parametrize("content, fragment", [
    (b"<?xml version='1.0'?><OpenSimDocument Version='40000'><InverseKinematicsTool name='ik'/></OpenSimDocument>",
     "not an OpenSim model (expected <OpenSimDocument> holding a <Model>, found <OpenSimDocument> > <InverseKinematicsTool>)"),
    (b"<MarkerSet><objects/></MarkerSet>", "found <MarkerSet> > <objects>"),
    (b"<OpenSimDocument", "not an OpenSim model (not valid XML"),
])
def test_other_xml_as_a_model_is_refused_naming_the_file(tmp_path, content, fragment):
    path = tmp_path / "m.osim"
    path.write_bytes(content)
    for read in (model.info, model.verify):
        with pytest.raises(PipelineError) as info:
            read(path)
        assert str(info.value).startswith(f"{path}: ") and fragment in str(info.value), str(info.value)


def test_the_dataset_models_pass_the_check():
    for name in (model.MODEL_NO_LOAD, model.MODEL_2KG):
        assert len(model.verify(data.path(name))) == 64
