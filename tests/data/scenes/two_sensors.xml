<!-- lightslice-mi's own test scene (CC0): a floor, a box and a sphere under a small area light,
     seen by two sensors; $light_x moves the light (one frame per value). -->
<scene version="3.0.0">
    <default name="resx" value="48"/>
    <default name="resy" value="32"/>
    <default name="spp" value="2"/>
    <default name="max_depth" value="4"/>
    <default name="integrator" value="path"/>
    <default name="light_x" value="0"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="0, 2, 6" target="0, 0.5, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <sensor type="perspective">
        <float name="fov" value="50"/>
        <transform name="to_world">
            <lookat origin="4, 3, 3" target="0, 0.5, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="grey"><rgb name="reflectance" value="0.6, 0.6, 0.6"/></bsdf>
    <shape type="rectangle">
        <transform name="to_world"><scale value="4"/><rotate x="1" angle="-90"/></transform>
        <ref id="grey"/>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale value="0.5"/><translate x="-0.8" y="0.5"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.2, 0.2"/></bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="0.9" y="0.6" z="0.3"/>
        <float name="radius" value="0.6"/>
        <bsdf type="roughconductor"><float name="alpha" value="0.2"/></bsdf>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="0.4"/><rotate x="1" angle="90"/><translate x="$light_x" y="3"/>
        </transform>
        <emitter type="area"><rgb name="radiance" value="30, 30, 30"/></emitter>
    </shape>
</scene>
